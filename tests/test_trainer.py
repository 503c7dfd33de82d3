"""The trainer: K runs trained at once (``learn_many``) equal each run trained alone, for the
package's policies and for one defined here with nothing but ``_build``/``compute_loss``/``_act``."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_decil import (
    BC,
    DeCIL,
    Demos,
    DiffusionPolicy,
    ImitationPolicy,
    JointBC,
    NoisyBC,
    StableBC,
)
from sb3_decil.errors import MethodOutputError
from sb3_decil.nn import SkipSumMLP
from sb3_decil.trainer import NotBatchableError, RunStack, StackedBatch, learn_many
from tests.helpers import ROUNDING, assert_same_logs, assert_same_training

OBS, ACT, N = 5, 2, 131  # batch 64: a last batch of 3 rows (the per-model path)
SETTINGS = {"hidden_dim": 16, "n_layers": 2}


def _spaces() -> tuple[spaces.Box, spaces.Box]:
    return (
        spaces.Box(-np.inf, np.inf, (OBS,), np.float32),
        spaces.Box(-2.0, 2.0, (ACT,), np.float32),
    )


def _demos(seed: int, executed: bool = False) -> Demos:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(N, OBS)).astype(np.float32) * (1 + seed)
    act = np.tanh(obs[:, :ACT] + 0.1 * rng.normal(size=(N, ACT))).astype(np.float32)
    next_obs = (obs + 0.1 * rng.normal(size=(N, OBS))).astype(np.float32)
    action_executed = rng.random(N) > 0.2 if executed else None
    return Demos.from_arrays(
        obs, act, next_obs, np.arange(N) * 3 // N, action_executed=action_executed
    )


class NoisyTwoHeads(ImitationPolicy):
    """A method the package does not know: two heads on input noise from ``generator``, drawn
    the way a user would write it (a tensor of the batch's shape, a per-row scale)."""

    def _build(self) -> None:
        self.first = SkipSumMLP(self.obs_dim, self.act_dim, self.hidden_dim, self.n_layers)
        self.second = torch.nn.Linear(self.obs_dim, self.act_dim)

    def compute_loss(self, batch, generator):
        noise = torch.randn(batch.obs.shape, generator=generator, device=batch.obs.device)
        scale = torch.rand(len(batch.obs), 1, generator=generator, device=batch.obs.device)
        noisy = batch.obs + 0.5 * scale * noise
        first = torch.nn.functional.mse_loss(self.first(noisy), batch.act)
        second = torch.nn.functional.mse_loss(self.second(noisy), batch.act)
        loss = first + 0.1 * second
        return loss, {"loss": loss, "first": first}

    def _act(self, obs):
        return self.first(obs)


class GlobalNoise(NoisyTwoHeads):
    """Draws from torch's global generator: not each run's own."""

    def compute_loss(self, batch, generator):
        noisy = batch.obs + torch.randn(batch.obs.shape)
        loss = torch.nn.functional.mse_loss(self.first(noisy), batch.act)
        return loss, {"loss": loss}


def _train_alone_and_together(cls, seeds, budget, **kwargs):
    obs_space, act_space = _spaces()
    demos = [_demos(s) for s in seeds]
    alone = [cls(obs_space, act_space, seed=s, **SETTINGS, **kwargs) for s in seeds]
    logs_alone = [
        p.learn_from_demos(d, gradient_steps=budget, batch_size=64)
        for p, d in zip(alone, demos, strict=True)
    ]
    together = [cls(obs_space, act_space, seed=s, **SETTINGS, **kwargs) for s in seeds]
    logs = learn_many(together, demos, gradient_steps=budget, batch_size=64)
    return alone, together, logs_alone, logs, demos


def test_a_policy_defined_outside_the_package_trains_as_k_runs() -> None:
    seeds = [3, 11, 7]
    alone, together, logs_alone, logs, demos = _train_alone_and_together(NoisyTwoHeads, seeds, 7)
    for a, b, log_a, log_b in zip(alone, together, logs_alone, logs, strict=True):
        assert_same_training(a, b)
        assert_same_logs(log_a, log_b)
    # the runs differ (own init, data and noise), so the equality above is no accident
    assert not torch.allclose(together[0].first.head.weight, together[1].first.head.weight)


def test_each_run_draws_from_its_own_generator() -> None:
    """Run k's noise is the one it draws alone: the same noise for all runs (or run 0's for
    every run) would train runs 1 and 2 differently from alone."""
    obs_space, act_space = _spaces()
    policies = [NoisyTwoHeads(obs_space, act_space, seed=s, **SETTINGS) for s in range(3)]
    for policy, s in zip(policies, range(3), strict=True):
        policy.fit_normalizers(_demos(s))
    batches = [p.to_batch(_demos(0)) for p in policies]
    stack = RunStack(policies)
    generators = [torch.Generator().manual_seed(100 + k) for k in range(3)]
    with torch.no_grad():
        _, parts = stack.loss(StackedBatch.stack(batches), generators)
    for k, policy in enumerate(policies):
        with torch.no_grad():
            _, alone = policy.compute_loss(batches[k], torch.Generator().manual_seed(100 + k))
        assert float(parts["run_first"][k]) == pytest.approx(float(alone["first"]), rel=1e-6)


def test_a_loss_that_cannot_run_batched_trains_one_run_after_another() -> None:
    obs_space, act_space = _spaces()
    runs = [GlobalNoise(obs_space, act_space, seed=s, **SETTINGS) for s in (0, 1)]
    with pytest.warns(UserWarning, match="global generator.*one after another"):
        logs = learn_many(runs, [_demos(0), _demos(1)], gradient_steps=3, batch_size=64)
    assert [log[-1]["steps"] for log in logs] == [3, 3]
    assert issubclass(NotBatchableError, TypeError)


@pytest.mark.parametrize(
    ("cls", "kwargs", "executed"),
    [
        (BC, {}, False),
        (NoisyBC, {"noise_std": 0.3}, False),
        (JointBC, {}, True),
        (DeCIL, {}, False),
        (DeCIL, {"noise_std_max": 0.6, "context_noise_std": 0.1}, True),
        (DeCIL, {"variant": "joint", "residual": "next_state"}, False),
        (DiffusionPolicy, {"n_diffusion_steps": 10}, False),
        pytest.param(
            StableBC,
            {"controlled_dims": [0, 1]},
            False,
            marks=pytest.mark.filterwarnings("ignore:StableBC's loss cannot run for K runs"),
        ),
    ],
    ids=[
        "BC",
        "NoisyBC",
        "JointBC-executed",
        "DeCIL",
        "DeCIL-noise-range-executed",
        "DeCIL-joint",
        "DiffusionPolicy",
        "StableBC",
    ],
)
def test_each_run_equals_training_it_alone(cls: type, kwargs: dict, executed: bool) -> None:
    """Equal up to float rounding (``tests.helpers.ROUNDING``): same init (the policy's seed),
    same batch order and noise (its own generator), its own gradient (the summed loss),
    elementwise Adam."""
    obs_space, act_space = _spaces()
    seeds = [3, 11, 7]
    demos = [_demos(s, executed) for s in seeds]
    budget = 2 * math.ceil(len(demos[0]) / 64) + 1  # the third epoch stops after one step
    alone = [cls(obs_space, act_space, seed=s, **SETTINGS, **kwargs) for s in seeds]
    logs_alone = [
        p.learn_from_demos(d, gradient_steps=budget, batch_size=64)
        for p, d in zip(alone, demos, strict=True)
    ]
    together = [cls(obs_space, act_space, seed=s, **SETTINGS, **kwargs) for s in seeds]
    logs = learn_many(together, demos, gradient_steps=budget, batch_size=64, seeds=[None, 11, None])
    for a, b, log_a, log_b, d in zip(alone, together, logs_alone, logs, demos, strict=True):
        assert_same_training(a, b)
        assert_same_logs(log_a, log_b)
        assert log_b[-1]["steps"] == budget
        obs = d.observations[:4]
        np.testing.assert_allclose(
            a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0], **ROUNDING
        )
        assert not b.training


def test_exported_runs_are_ordinary_policies(tmp_path) -> None:
    obs_space, act_space = _spaces()
    runs = [BC(obs_space, act_space, seed=s, **SETTINGS) for s in (0, 1)]
    learn_many(runs, [_demos(0), _demos(1)], n_epochs=1)
    path = tmp_path / "run1.safetensors"
    runs[1].save(path)
    loaded = BC.load(path, device="cpu")
    obs = _demos(1).observations[:3]
    np.testing.assert_array_equal(loaded.predict(obs)[0], runs[1].predict(obs)[0])


def test_learn_many_refuses_mismatched_runs() -> None:
    obs_space, act_space = _spaces()
    with pytest.raises(ValueError, match="same settings"):
        learn_many(
            [BC(obs_space, act_space, hidden_dim=8), BC(obs_space, act_space, hidden_dim=16)],
            [_demos(0), _demos(1)],
        )
    with pytest.raises(ValueError, match="one demo set per policy"):
        learn_many([BC(obs_space, act_space, **SETTINGS)], [_demos(0), _demos(1)])
    with pytest.raises(TypeError, match="policies must be a list with one entry per run"):
        learn_many(BC(obs_space, act_space, **SETTINGS), [_demos(0)])
    with pytest.raises(TypeError, match="demos must be a list with one entry per run"):
        learn_many([BC(obs_space, act_space, **SETTINGS)], _demos(0))
    short = Demos.from_arrays(
        *(x[:100] for x in (_demos(1).observations, _demos(1).actions, _demos(1).next_observations))
    )
    with pytest.raises(ValueError, match="same number of transitions"):
        learn_many(
            [BC(obs_space, act_space, **SETTINGS), BC(obs_space, act_space, **SETTINGS)],
            [_demos(0), short],
        )


@pytest.mark.parametrize(
    ("second", "kwargs", "match"),
    [
        ("short", {}, "same number of transitions"),
        ("same", {"seeds": [0, -1]}, "seed"),
        ("same", {"batch_size": 0}, "batch_size"),
    ],
)
def test_a_refused_learn_many_leaves_every_run_untrained(second, kwargs, match) -> None:
    # the checks run before any run's normalizers are fitted: a refused call must not leave
    # the first runs looking trained (predicting with fitted normalizers and random weights)
    obs_space, act_space = _spaces()
    runs = [BC(obs_space, act_space, **SETTINGS), BC(obs_space, act_space, **SETTINGS)]
    data = (
        _demos(1)
        if second == "same"
        else Demos.from_arrays(
            *(
                x[:100]
                for x in (_demos(1).observations, _demos(1).actions, _demos(1).next_observations)
            )
        )
    )
    with pytest.raises(ValueError, match=match):
        learn_many(runs, [_demos(0), data], **kwargs)
    for run in runs:
        assert not run.is_fitted
        with pytest.warns(UserWarning, match="not trained yet"):
            run.predict(np.zeros(OBS, np.float32))


def test_demo_actions_beyond_the_action_bounds_get_a_warning() -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(40, 3)).astype(np.float32)
    inside = Demos.from_arrays(obs[:-1], rng.uniform(-1, 1, (39, 2)), obs[1:])
    beyond = Demos.from_arrays(obs[:-1], rng.uniform(-10, 10, (39, 2)), obs[1:])
    policy = BC(
        spaces.Box(-np.inf, np.inf, (3,)), spaces.Box(-1, 1, (2,)), hidden_dim=8, n_layers=1
    )
    with pytest.warns(UserWarning, match=r"actions go beyond the action space's bounds \(dim"):
        policy.learn_from_demos(beyond, gradient_steps=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.learn_from_demos(inside, gradient_steps=1)


def test_more_training_on_demos_outside_the_first_normalizers_gets_a_warning() -> None:
    first = _demos(0)
    policy = BC(*_spaces(), **SETTINGS)
    policy.learn_from_demos(first, gradient_steps=1)
    fitted = policy.obs_normalizer.mean.clone(), policy.obs_normalizer.scale.clone()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same demos, or a few of their episodes: no warning
        policy.learn_from_demos(first, gradient_steps=1)
        policy.learn_from_demos(first.select_episodes([1]), gradient_steps=1)
    for scale, shift in ((10.0, 0.0), (1.0, 5.0)):
        other = Demos.from_arrays(
            first.observations * scale + shift,
            first.actions,
            first.next_observations * scale + shift,
            first.episode_index,
        )
        with pytest.warns(UserWarning, match=r"states lie outside the normalizers .*dim \d"):
            policy.learn_from_demos(other, gradient_steps=1)
    torch.testing.assert_close(policy.obs_normalizer.mean, fitted[0], rtol=0, atol=0)
    torch.testing.assert_close(policy.obs_normalizer.scale, fitted[1], rtol=0, atol=0)


class WrongLossForm(NoisyTwoHeads):
    """compute_loss returning ``form``: each a mistake a method author makes."""

    form = "scalar"

    def compute_loss(self, batch, generator):
        per_row = ((self.first(batch.obs) - batch.act) ** 2).mean(dim=1)
        loss = per_row.mean()
        return {
            "per row": lambda: (per_row, {"loss": loss}),  # reduction="none" forgotten
            "bare tensor": lambda: loss,
            "no loss part": lambda: (loss, {"mse": loss}),
            "float part": lambda: (loss, {"loss": loss, "scale": 0.5}),
        }[self.form]()


@pytest.mark.parametrize(
    ("form", "match"),
    [
        ("per row", r"scalar loss \(a 0-dim tensor.*got \(64,\)"),
        ("bare tensor", r"must return \(loss, parts\)"),
        ("no loss part", "a dict with 'loss' among them"),
        ("float part", "part 'scale' must be a tensor"),
    ],
)
@pytest.mark.parametrize("k_runs", [False, True], ids=["learn_from_demos", "learn_many"])
def test_a_loss_of_the_wrong_form_is_named_before_any_step(form, match, k_runs) -> None:
    obs_space, act_space = _spaces()
    cls = type("WrongLoss", (WrongLossForm,), {"form": form})
    runs = [cls(obs_space, act_space, seed=s, **SETTINGS) for s in (0, 1)]
    before = [{k: v.clone() for k, v in p.state_dict().items()} for p in runs]
    with warnings.catch_warnings(), pytest.raises(MethodOutputError, match=match):
        warnings.simplefilter("ignore")  # a loss that vmap refuses trains one run at a time
        if k_runs:
            learn_many(runs, [_demos(0), _demos(1)], gradient_steps=3, batch_size=64)
        else:
            runs[0].learn_from_demos(_demos(0), gradient_steps=3, batch_size=64)
    for policy, state in zip(runs, before, strict=True):  # no step was taken
        for name, tensor in policy.state_dict().items():
            if not name.endswith(("mean", "scale", "fitted")):
                assert torch.equal(tensor, state[name]), name


def test_a_loss_drawing_from_torch_global_generator_gets_a_warning() -> None:
    obs_space, act_space = _spaces()
    with pytest.warns(UserWarning, match="global random generator.*same seed will not give"):
        GlobalNoise(obs_space, act_space, seed=0, **SETTINGS).learn_from_demos(
            _demos(0), gradient_steps=2, batch_size=64
        )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a loss drawing from its generator: no warning
        NoisyTwoHeads(obs_space, act_space, seed=0, **SETTINGS).learn_from_demos(
            _demos(0), gradient_steps=2, batch_size=64
        )


class PlainScale(NoisyTwoHeads):
    """Keeps a per-run noise scale from ``_prepare`` in a plain attribute, or in a buffer."""

    as_buffer = False

    def _prepare(self, train_data) -> None:
        scale = torch.tensor(0.1 * (1 + self.seed), device=train_data.obs.device)  # per run
        if self.as_buffer:
            self.register_buffer("noise_scale", scale, persistent=False)
        else:
            self.noise_scale = scale

    def compute_loss(self, batch, generator):
        noise = torch.randn(batch.obs.shape, generator=generator, device=batch.obs.device)
        loss = torch.nn.functional.mse_loss(
            self.first(batch.obs + self.noise_scale * noise), batch.act
        )
        return loss, {"loss": loss}


@pytest.mark.parametrize("as_buffer", [False, True], ids=["plain attribute", "buffer"])
def test_per_run_state_in_a_plain_attribute_trains_one_run_after_another(as_buffer) -> None:
    """Stacked, the runs would share run 0's plain attribute; they train alone then, as
    exactly as a buffer lets them train together."""
    cls = type("Scale", (PlainScale,), {"as_buffer": as_buffer})
    seeds = [2, 5]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        alone, together, logs_alone, logs, _ = _train_alone_and_together(cls, seeds, 4)
    for a, b in zip(alone, together, strict=True):
        assert_same_training(a, b)
    fell_back = [w for w in caught if "noise_scale differs between runs" in str(w.message)]
    assert len(fell_back) == (0 if as_buffer else 1)
