"""K runs trained as one batched model equal each run trained alone (sb3_decil.batched)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_decil import BC, DeCIL, Demos, DiffusionPolicy, JointBC, NoisyBC
from sb3_decil.batched import learn_many
from sb3_decil.nn import BatchedSkipSumMLP, SkipSumMLP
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


def test_batched_mlp_matches_each_mlp_bit_for_bit() -> None:
    torch.manual_seed(0)
    mlps = [SkipSumMLP(OBS, ACT, 16, 3) for _ in range(3)]
    batched = BatchedSkipSumMLP.stack(mlps)
    x = torch.randn(3, 7, OBS)
    out = batched(x)
    for k, mlp in enumerate(mlps):
        assert torch.equal(out[k], mlp(x[k]))
    exported = batched.export_model(1, SkipSumMLP(OBS, ACT, 16, 3))
    assert_same_training(exported, mlps[1], exact=True)


@pytest.mark.parametrize(
    ("cls", "kwargs", "executed"),
    [
        (BC, {}, False),
        (NoisyBC, {"noise_std": 0.3}, False),
        (JointBC, {}, True),
        (DeCIL, {}, False),
        (DeCIL, {"noise_std_max": 0.6, "context_noise_std": 0.1}, True),
        (DeCIL, {"variant": "joint", "residual": "next_state"}, False),
    ],
    ids=["BC", "NoisyBC", "JointBC-executed", "DeCIL", "DeCIL-noise-range-executed", "DeCIL-joint"],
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
        np.testing.assert_allclose(a.predict(obs)[0], b.predict(obs)[0], **ROUNDING)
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
    with pytest.raises(TypeError, match="DiffusionPolicy"):
        learn_many([DiffusionPolicy(obs_space, act_space, **SETTINGS)], [_demos(0)])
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
        with pytest.raises(RuntimeError, match="not trained yet"):
            run.predict(np.zeros(OBS, np.float32))
