"""Method tests of DART: clean labels under noisy execution, Sigma from the learner's errors."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_decil import (
    BC,
    DeCIL,
    Demos,
    HyperparameterError,
    IntersectionExpert,
    SpaceMismatchError,
    load_policy,
)
from sb3_decil.algorithms import DART
from sb3_decil.algorithms import dart as dart_module
from sb3_decil.algorithms.dart import learn_many_from_demos, learn_many_from_expert
from sb3_decil.envs import IntersectionEnv
from sb3_decil.envs.intersection import ROBOT_GOAL, clip_to_unit_norm
from sb3_decil.trainer import learn_many
from tests.helpers import TINY, assert_same_logs, assert_same_training


def linear_expert(obs: np.ndarray) -> np.ndarray:
    """A deterministic expert: heads to the robot goal at up to unit speed per axis."""
    return np.clip((ROBOT_GOAL - np.asarray(obs)[..., :2]) / 5.0, -1.0, 1.0).astype(np.float32)


class RecordingEnv(gym.Wrapper):
    """Records every action the env receives."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.received: list[np.ndarray] = []

    def step(self, action):
        self.received.append(np.array(action, dtype=np.float32))
        return self.env.step(action)


class RecordingFactory:
    """make_env(seed) for DART that keeps every env it made."""

    def __init__(self) -> None:
        self.envs: list[RecordingEnv] = []

    def __call__(self, seed: int) -> gym.Env:
        env = RecordingEnv(IntersectionEnv())
        self.envs.append(env)
        return env

    def executed(self) -> np.ndarray:
        return np.concatenate([np.stack(env.received) for env in self.envs])


def _spaces(env) -> tuple[gym.Space, gym.Space]:
    return env.observation_space, env.action_space


def _dart(env, **kwargs) -> DART:
    return DART(*_spaces(env), seed=0, **{**TINY, **kwargs})


def _rows_after(dart: DART, start: int) -> Demos:
    data = dart.data
    return Demos(
        data.observations[start:],
        data.actions[start:],
        data.next_observations[start:],
        data.episode_index[start:],
    )


def test_dart_labels_are_clean_expert_actions_while_executed_actions_are_noisy(intersection_env):
    dart = _dart(intersection_env)
    sigma = np.diag([0.04, 0.09])
    dart.noise_covariance.copy_(torch.as_tensor(sigma, dtype=torch.float32))
    factory = RecordingFactory()
    dart.learn_from_expert(
        factory, linear_expert, n_iterations=1, episodes_per_iteration=5, n_epochs=1
    )
    data, executed = dart.data, factory.executed()
    assert len(data) == len(executed) == 100
    np.testing.assert_array_equal(data.actions, linear_expert(data.observations))  # clean labels
    # x_{t+1} followed the noisy action, not the label (except where clipping undid the noise)
    np.testing.assert_array_equal(data.action_executed, np.all(executed == data.actions, axis=1))
    assert data.action_executed.mean() < 0.5
    noise = executed - data.actions
    assert np.all(np.abs(noise).max(axis=0) > 0.05)
    np.testing.assert_allclose(noise.std(axis=0), np.sqrt(np.diag(sigma)), rtol=0.3)
    # the visited states follow the executed (noisy) actions, not the labels
    np.testing.assert_allclose(
        data.next_observations[:, :2],
        data.observations[:, :2] + clip_to_unit_norm(executed),
        atol=1e-5,
    )
    assert not np.allclose(
        data.next_observations[:, :2], data.observations[:, :2] + clip_to_unit_norm(data.actions)
    )


@pytest.mark.parametrize("covariance", [[[0.04, 0.03], [0.03, 0.09]], [[0.04, 0.06], [0.06, 0.09]]])
def test_sample_noise_has_the_covariance_it_is_given(covariance):
    # a correlated and a singular (rank-1) covariance: per-dim stds alone would not show it
    rng = np.random.default_rng(0)
    draws = np.stack([dart_module.sample_noise(np.array(covariance), rng) for _ in range(20_000)])
    np.testing.assert_allclose(np.cov(draws.T), covariance, atol=4e-3)
    assert np.abs(draws.mean(axis=0)).max() < 0.01


def test_a_second_learn_from_demos_retrains_on_all_the_data(intersection_env, intersection_demos):
    first, second = intersection_demos.split(val_episodes=4)
    dart = _dart(intersection_env)
    dart.learn_from_demos(first, gradient_steps=5)
    dart.learn_from_demos(second, gradient_steps=5)
    both = dart_module.concatenate_demos(first, second)
    alone = BC(intersection_env.observation_space, intersection_env.action_space, seed=0, **TINY)
    alone.learn_from_demos(both, gradient_steps=5, seed=0)
    obs = intersection_demos.observations
    np.testing.assert_array_equal(dart.predict(obs)[0], alone.predict(obs)[0])


def test_sigma_starts_at_zero_so_iteration_zero_is_plain_demonstration(intersection_env):
    dart = _dart(intersection_env)
    factory = RecordingFactory()
    history = dart.learn_from_expert(factory, linear_expert, n_iterations=1, n_epochs=1)
    np.testing.assert_array_equal(factory.executed(), dart.data.actions)
    assert dart.data.action_executed is None
    assert history[0]["noise_trace"] == 0.0 and history[0]["iteration"] == 0


def _expected_sigma(policy, demos: Demos) -> np.ndarray:
    """The paper's estimate, written out: per episode (1/T) sum_t e e^T, averaged."""
    predicted, _ = policy.predict(demos.observations)
    per_episode = []
    for episode in np.unique(demos.episode_index):
        e = (demos.actions - predicted)[demos.episode_index == episode].astype(np.float64)
        per_episode.append(e.T @ e / len(e))
    return np.mean(per_episode, axis=0)


@pytest.mark.parametrize("noise_estimate", ["heldout", "train"])
def test_sigma_is_the_learner_error_covariance_on_the_supervisor_states(
    intersection_env, noise_estimate
):
    traces = {}
    for n_epochs in (1, 1500):  # an untrained and a trained learner
        dart = _dart(intersection_env, noise_estimate=noise_estimate)
        first = dart.learn_from_expert(
            RecordingFactory(), linear_expert, n_iterations=1, n_epochs=n_epochs
        )
        # no trained learner before the first data: both estimates use the retrained one
        np.testing.assert_allclose(
            dart.noise_covariance.numpy(), _expected_sigma(dart, dart.data), rtol=1e-5, atol=1e-7
        )
        start, deployed = len(dart.data), copy.deepcopy(dart.learner)
        history = dart.learn_from_expert(
            RecordingFactory(), linear_expert, n_iterations=1, n_epochs=n_epochs
        )
        new = _rows_after(dart, start)
        # heldout: the learner that was deployed while collecting them; train: the retrained one
        learner = deployed if noise_estimate == "heldout" else dart
        np.testing.assert_allclose(
            dart.noise_covariance.numpy(), _expected_sigma(learner, new), rtol=1e-5, atol=1e-7
        )
        assert history[0]["noise_trace"] == pytest.approx(first[0]["next_noise_trace"])
        assert history[0]["noise_trace"] > 0  # the second round ran with the first's Sigma
        traces[n_epochs] = history[0]["next_noise_trace"]
    assert traces[1] > 2.5 * traces[1500]  # Sigma follows the learner's error down


def test_heldout_sigma_is_not_the_training_error(intersection_env):
    """A learner that memorizes its data has ~0 training error; its held-out one is not."""
    sigmas = {}
    for noise_estimate in ("heldout", "train"):
        dart = _dart(intersection_env, noise_estimate=noise_estimate, hidden_dim=64)
        dart.learn_from_expert(
            lambda seed: IntersectionEnv(), IntersectionExpert(), n_iterations=2, n_epochs=300
        )
        sigmas[noise_estimate] = float(dart.noise_covariance.trace())
    assert sigmas["heldout"] > 3 * sigmas["train"]  # measured: 0.32 vs 0.072


def test_sigma_with_known_errors_and_the_alpha_scaling(intersection_env, intersection_demos):
    dart = _dart(intersection_env)
    dart.learn_from_demos(intersection_demos, n_epochs=2)
    predicted, _ = dart.predict(intersection_demos.observations)
    rng = np.random.default_rng(0)
    errors = rng.multivariate_normal([0, 0], [[0.04, 0.01], [0.01, 0.02]], len(predicted))
    shifted = Demos(
        intersection_demos.observations,
        (predicted + errors).astype(np.float32),
        intersection_demos.next_observations,
        intersection_demos.episode_index,
    )
    sigma = dart.estimate_noise(shifted)
    np.testing.assert_allclose(sigma, _expected_sigma(dart, shifted), rtol=1e-6)
    np.testing.assert_allclose(sigma, [[0.04, 0.01], [0.01, 0.02]], atol=0.008)
    scaled = _dart(intersection_env, alpha=2.0)
    scaled.load_state_dict(dart.state_dict())
    scaled_sigma = scaled.estimate_noise(shifted)
    np.testing.assert_allclose(np.trace(scaled_sigma), 2.0 / 20)  # trace alpha / T, T = 20
    np.testing.assert_allclose(scaled_sigma / np.trace(scaled_sigma), sigma / np.trace(sigma))


def test_learn_from_demos_alone_is_bc_on_the_demos(intersection_env, intersection_demos):
    dart = _dart(intersection_env)
    bc = BC(intersection_env.observation_space, intersection_env.action_space, seed=0, **TINY)
    dart.learn_from_demos(intersection_demos, n_epochs=5, batch_size=64)
    bc.learn_from_demos(intersection_demos, n_epochs=5, batch_size=64)
    obs = np.random.default_rng(0).uniform(-10, 10, (50, 4)).astype(np.float32)
    np.testing.assert_array_equal(dart.predict(obs)[0], bc.predict(obs)[0])
    np.testing.assert_allclose(
        dart.noise_covariance.numpy(), _expected_sigma(dart, intersection_demos), rtol=1e-5
    )
    assert float(dart.noise_covariance.trace()) > 0


def test_a_bad_budget_is_refused_before_the_demos_join_the_data(
    intersection_env, intersection_demos
):
    dart = _dart(intersection_env)
    dart.learn_from_demos(intersection_demos, gradient_steps=3, batch_size=64)
    with pytest.raises(ValueError, match="not both"):
        dart.learn_from_demos(intersection_demos, n_epochs=1, gradient_steps=3)
    assert len(dart.data) == len(intersection_demos)


def test_a_round_whose_retraining_fails_leaves_the_data_as_they_were(
    intersection_env, intersection_demos, monkeypatch
):
    dart = _dart(intersection_env)
    dart.learn_from_demos(intersection_demos, gradient_steps=3)
    for bad in ({"batch_size": 0}, {"seed": -1}, {"seed": 1.5}):
        with pytest.raises(ValueError, match="batch_size|seed"):
            dart.learn_from_demos(intersection_demos, gradient_steps=3, **bad)
    monkeypatch.setattr(BC, "learn_from_demos", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        dart.learn_from_demos(intersection_demos, gradient_steps=3)
    with pytest.raises(ZeroDivisionError):
        dart.learn_from_expert(lambda seed: IntersectionEnv(), IntersectionExpert(), 1, 1)
    assert len(dart.data) == len(intersection_demos)
    assert dart.data.n_episodes == intersection_demos.n_episodes


def test_a_wrong_env_or_expert_is_named_and_leaves_dart_usable(
    intersection_env, intersection_demos
):
    dart = _dart(intersection_env)
    with pytest.raises(SpaceMismatchError, match=r"make_env\(seed\)'s"):
        dart.learn_from_expert(lambda seed: gym.make("Pendulum-v1"), linear_expert, 1, 1)
    with pytest.raises(ValueError, match="the expert returned an action with NaN"):
        dart.learn_from_expert(lambda seed: IntersectionEnv(), lambda obs: np.full(2, np.nan), 1, 1)
    with pytest.raises(ValueError, match=r"the expert must return actions of shape \(2,\)"):
        dart.learn_from_expert(lambda seed: IntersectionEnv(), lambda obs: np.zeros(3), 1, 1)
    assert dart.data is None
    dart.learn_from_demos(intersection_demos, gradient_steps=3)
    assert len(dart.data) == len(intersection_demos)
    wide = Demos(
        intersection_demos.observations,
        np.zeros((len(intersection_demos), 1), np.float32),
        intersection_demos.next_observations,
        intersection_demos.episode_index,
    )
    with pytest.raises(SpaceMismatchError, match="action"):
        dart.estimate_noise(wide)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_iterations": 1.5},
        {"n_iterations": "2"},
        {"n_iterations": 0},
        {"episodes_per_iteration": 2.0},
        {"seed": -1},
        {"seed": 1.5},
        {"seed": True},
    ],
)
def test_bad_counts_and_seeds_of_learn_from_expert_are_named(intersection_env, kwargs):
    dart = _dart(intersection_env)
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        dart.learn_from_expert(lambda seed: IntersectionEnv(), IntersectionExpert(), **kwargs)
    assert dart.data is None and not dart.history


def test_lockstep_runs_must_be_distinct_darts(intersection_env, intersection_demos):
    dart = _dart(intersection_env)
    with pytest.raises(TypeError, match="every run must be a DART, got a BC"):
        learn_many_from_demos(
            [BC(intersection_env.observation_space, intersection_env.action_space)],
            [intersection_demos],
        )
    with pytest.raises(ValueError, match="appears twice"):
        learn_many_from_demos([dart, dart], [intersection_demos] * 2)
    with pytest.raises(ValueError, match="appears twice"):
        learn_many_from_expert(
            [dart, dart], lambda seed: IntersectionEnv(), [linear_expert, IntersectionExpert()]
        )
    assert dart.data is None


def test_decil_learner_with_options_saves_and_loads_as_dart(
    intersection_env, intersection_demos, tmp_path
):
    dart = _dart(intersection_env, learner="DeCIL", learner_options={"variant": "joint"})
    assert isinstance(dart.learner, DeCIL) and dart.learner.variant == "joint"
    assert dart.learner_options == '{"variant": "joint"}'
    dart.learn_from_demos(intersection_demos, n_epochs=2)
    dart.save(tmp_path / "dart.safetensors")
    loaded = load_policy(tmp_path / "dart.safetensors")
    assert type(loaded) is DART and isinstance(loaded.learner, DeCIL)
    assert loaded.hyperparameters == dart.hyperparameters
    torch.testing.assert_close(loaded.noise_covariance, dart.noise_covariance, rtol=0, atol=0)
    obs = intersection_demos.observations
    np.testing.assert_array_equal(loaded.predict(obs)[0], dart.predict(obs)[0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"learner": "Nope"}, "registered sb3_decil policy"),
        ({"learner": "DART"}, "supervised policy"),
        ({"learner": "MOReL"}, "supervised policy"),
        ({"learner_options": "[1]"}, "JSON object"),
        ({"learner_options": "{"}, "not JSON"),
        ({"learner_options": {"seed": 3}}, "repeat DART's own settings"),
        ({"learner": "DeCIL", "learner_options": {"noise_std": -1}}, "noise_std"),
        ({"alpha": 0.0}, "alpha"),
    ],
)
def test_bad_dart_settings_are_refused(intersection_env, kwargs, match):
    with pytest.raises(HyperparameterError, match=match):
        _dart(intersection_env, **kwargs)


def test_learn_from_expert_needs_an_env_factory_not_an_env(intersection_env):
    dart = _dart(intersection_env)
    for wrong in (intersection_env, lambda a, b: gym.make("sb3_decil/Intersection-v0")):
        with pytest.raises(TypeError, match="make_env must"):
            dart.learn_from_expert(wrong, IntersectionExpert(), n_iterations=1)
    assert len(dart.history) == 0


def test_learn_from_expert_takes_make_env_with_or_without_the_seed(intersection_env):
    """Each episode's env is reset with its seed, so a factory without arguments gives the
    same run as one taking the seed."""
    runs = []
    for make_env in (lambda seed: IntersectionEnv(), lambda: IntersectionEnv()):
        dart = _dart(intersection_env)
        history = dart.learn_from_expert(make_env, IntersectionExpert(), 1, 1, n_epochs=1)
        runs.append((history, dart.data.observations))
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_learn_many_from_demos_needs_one_demo_set_per_run(intersection_env, intersection_demos):
    darts = [_dart(intersection_env), _dart(intersection_env)]
    with pytest.raises(TypeError, match=r"one per DART run \(the same demos for all"):
        learn_many_from_demos(darts, intersection_demos)
    assert all(dart.data is None for dart in darts)


def test_learn_from_expert_with_the_intersection_expert_records_its_history(intersection_env):
    dart = _dart(intersection_env)
    history = dart.learn_from_expert(
        lambda seed: gym.make("sb3_decil/Intersection-v0"),
        IntersectionExpert(),
        n_iterations=2,
        episodes_per_iteration=1,
        n_epochs=2,
    )
    assert [h["iteration"] for h in history] == [0, 1]
    assert [h["transitions"] for h in history] == [20, 40]
    assert history[1]["noise_trace"] == pytest.approx(history[0]["next_noise_trace"])
    with pytest.raises(ValueError, match="n_iterations"):
        dart.learn_from_expert(lambda seed: intersection_env, linear_expert, n_iterations=0)


@pytest.mark.parametrize("learner", ["BC", "DeCIL"])
def test_runs_in_lockstep_end_as_each_run_alone(
    intersection_env, intersection_demos, learner, monkeypatch
):
    """learn_many_from_demos / learn_many_from_expert train the K learners of a round as one
    batched model; each run must end exactly as its own learn_from_demos + learn_from_expert."""
    settings = {"learner": learner, "n_epochs": 2}
    make_env = lambda seed: gym.make("sb3_decil/Intersection-v0")  # noqa: E731
    initial = [intersection_demos.select_episodes(range(k, k + 2)) for k in range(3)]
    rounds = {"n_iterations": 2, "episodes_per_iteration": 2, "n_epochs": 3}

    def run(seed: int) -> DART:
        space = (intersection_env.observation_space, intersection_env.action_space)
        return DART(*space, seed=seed, learner=settings["learner"], **TINY)

    alone = [run(seed) for seed in (0, 5, 9)]
    for policy, demos in zip(alone, initial, strict=True):
        policy.learn_from_demos(demos, n_epochs=settings["n_epochs"])
        policy.learn_from_expert(make_env, IntersectionExpert(), **rounds)
    together = [run(seed) for seed in (0, 5, 9)]
    batched_rounds = []

    def counting_learn_many(*args, **kwargs):
        batched_rounds.append(len(args[0]))
        return learn_many(*args, **kwargs)

    monkeypatch.setattr(dart_module, "learn_many", counting_learn_many)
    learn_many_from_demos(together, initial, n_epochs=settings["n_epochs"])
    learn_many_from_expert(together, make_env, [IntersectionExpert() for _ in together], **rounds)
    for a, b in zip(alone, together, strict=True):
        assert_same_logs(a.history, b.history)
        assert_same_training(a, b)
    assert batched_rounds == [3, 3, 3]  # the initial fit and both rounds: one batched model
    assert alone[0].history != alone[1].history  # the seeds matter
    with pytest.raises(ValueError, match="own expert"):
        expert = IntersectionExpert()
        learn_many_from_expert(together[:2], make_env, [expert, expert], n_iterations=1)


def test_the_run_holds_the_data_and_history_and_the_policy_what_it_deploys(
    intersection_env, intersection_demos
):
    dart = _dart(intersection_env)
    assert isinstance(dart.run, dart_module.DARTRun) and dart.run.policy is dart
    dart.learn_from_demos(intersection_demos, gradient_steps=3)
    dart.learn_from_expert(lambda seed: IntersectionEnv(), IntersectionExpert(), 1, 1, n_epochs=1)
    assert dart.data is dart.run.data and dart.history is dart.run.history
    assert len(dart.history) == 1 and len(dart.data) == len(intersection_demos) + 20
    # what a checkpoint holds: the deployed learner, Sigma and the normalizers (copies of the
    # learner's); not the data or the history
    keys = set(dart.state_dict())
    assert {"noise_covariance", "obs_normalizer.mean"} <= keys
    assert {f"learner.{key}" for key in dart.learner.state_dict()} <= keys
    torch.testing.assert_close(dart.obs_normalizer.mean, dart.learner.obs_normalizer.mean)


@pytest.mark.parametrize("learner", ["BC", "DeCIL"])
def test_dart_builds_on_the_meta_device_with_its_learner(intersection_env, learner):
    # what load_policy's layout check builds: every tensor, the learner's included, on meta
    with torch.device("meta"):
        skeleton = DART(*_spaces(intersection_env), device="meta", learner=learner, **TINY)
    assert skeleton.learner.device.type == "meta"
    real = _dart(intersection_env, learner=learner)
    assert {k: v.shape for k, v in skeleton.state_dict().items()} == {
        k: v.shape for k, v in real.state_dict().items()
    }
    assert all(v.device.type == "meta" for v in skeleton.state_dict().values())
