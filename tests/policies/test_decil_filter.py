"""DeCIL as a learned state filter (``inference="filter"`` and ``"adaptive_filter"``): recurrent
predict through SB3's API."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_decil import DeCIL, Demos, load_policy
from sb3_decil.errors import HyperparameterError
from sb3_decil.evaluation import run_episodes
from sb3_decil.policies.decil import ADAPTIVE_STATE
from tests.helpers import TINY, box_space

DECAY = 0.8  # closed loop of the toy system: x_{t+1} = x_t + 0.2 u_t with u_t = -x_t


def _linear_demos(n_episodes: int, seed: int, steps: int = 25) -> Demos:
    """Expert episodes of x_{t+1} = x_t + 0.2 u, u = -x (2-D), starts uniform in [-5, 5]^2."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        x = [rng.uniform(-5, 5, size=2)]
        for _ in range(steps):
            x.append(DECAY * x[-1])
        observations = np.asarray(x, np.float32)
        episodes.append({"observations": observations, "actions": -observations[:-1]})
    return Demos.from_episodes(episodes)


@pytest.fixture(scope="module")
def linear_filter():
    demos = _linear_demos(40, seed=0)
    policy = DeCIL(
        box_space(2), box_space(2), inference="filter", noise_std=0.5, context_noise_std=0.5,
        residual="state", hidden_dim=64, n_layers=2, seed=0,
    )  # fmt: skip
    policy.learn_from_demos(demos, n_epochs=300, batch_size=256)
    return policy, demos


@pytest.fixture(params=["filter", "adaptive_filter"])
def filter_policy(request, linear_filter):
    """The trained linear-system filter in each recurrent mode (a copy: the module's stays)."""
    policy = copy.deepcopy(linear_filter[0])
    policy.set_inference(request.param)
    return policy


def _run_filter(policy, observations: np.ndarray) -> tuple[np.ndarray, tuple]:
    """Filter estimates along one episode of (T, dim) noisy observations, and the last state."""
    estimates, state = [], None
    for t, obs in enumerate(observations):
        _, state = policy.predict(obs, state=state, episode_start=np.array([t == 0]))
        estimates.append(state[0][0])
    return np.asarray(estimates), state


def _estimate_errors(policy, demos: Demos, k: float) -> tuple[float, float, list[tuple]]:
    """Mean squared error of the raw observation and of the estimate over 20 held-out episodes
    seen through Gaussian noise of k x each dim's demo std, and each episode's last state."""
    held_out = _linear_demos(20, seed=1)
    rng = np.random.default_rng(2)
    std = demos.states().std(axis=0)
    obs_errors, filter_errors, last_states = [], [], []
    for episode in range(held_out.n_episodes):
        states = held_out.observations[held_out.episode_index == episode]
        noisy = states + k * std * rng.normal(size=states.shape)
        estimates, last = _run_filter(policy, noisy.astype(np.float32))
        obs_errors.append(np.mean((noisy[1:] - states[1:]) ** 2))
        filter_errors.append(np.mean((estimates[1:] - states[1:]) ** 2))
        last_states.append(last)
    return float(np.mean(obs_errors)), float(np.mean(filter_errors)), last_states


def test_filter_estimate_beats_the_raw_observation_on_a_linear_system(linear_filter):
    policy, demos = linear_filter
    obs_error, filter_error, _ = _estimate_errors(policy, demos, k=0.5)
    assert filter_error < 0.5 * obs_error, (filter_error, obs_error)
    # The correction uses o_t (a Kalman-like gain of ~0.45 measured): a filter that only
    # propagates f(x_hat), what d learns without context noise, would ignore this change.
    _, state = policy.predict(np.ones(2, np.float32))
    _, low = policy.predict(np.zeros(2, np.float32), state=state)
    _, high = policy.predict(np.full(2, 2.0, np.float32), state=state)
    assert np.all(high[0] - low[0] > 0.4), (low, high)


def test_adaptive_filter_measures_the_noise_and_passes_clean_observations(linear_filter):
    """Its noise estimate is the true variance (k^2 in normalized units); with noise its error
    is below half the raw observation's, without noise it keeps o_t where the plain filter
    strays."""
    policy, demos = linear_filter
    adaptive = copy.deepcopy(policy)
    adaptive.set_inference("adaptive_filter")
    obs_error, adaptive_error, last_states = _estimate_errors(adaptive, demos, k=0.5)
    assert adaptive_error < 0.5 * obs_error, (adaptive_error, obs_error)
    noise_var = np.mean([state[3][0] for state in last_states], axis=0)
    np.testing.assert_allclose(noise_var, 0.25, rtol=0.25)
    _, clean_error, _ = _estimate_errors(adaptive, demos, k=0.0)
    _, plain_clean_error, _ = _estimate_errors(policy, demos, k=0.0)
    assert clean_error < 0.05 * plain_clean_error, (clean_error, plain_clean_error)


@pytest.mark.slow
def test_unrolled_training_beats_the_adaptive_filter_of_the_default_training():
    """Trained through the adaptive filter as it runs (``unroll``), on clean demos only, its
    estimate on held-out episodes under sensor noise of 1x and 2x the demo std is closer to the
    true state than the same recursion's on a DeCIL trained without unrolling; clean
    observations still pass through (estimate error ~0)."""
    demos = _linear_demos(40, seed=0)
    errors = {}
    for unroll in (None, "adaptive_filter"):
        policy = DeCIL(
            box_space(2), box_space(2), inference="adaptive_filter", unroll=unroll,
            hidden_dim=64, n_layers=2, seed=0,
        )  # fmt: skip
        policy.learn_from_demos(demos, n_epochs=200, batch_size=256, progress_bar=False)
        errors[unroll] = [_estimate_errors(policy, demos, k)[1] for k in (0.0, 1.0, 2.0)]
    default, unrolled = errors[None], errors["adaptive_filter"]
    assert unrolled[0] < 1e-3, errors
    assert unrolled[1] < 0.95 * default[1] and unrolled[2] < 0.85 * default[2], errors


def test_unroll_needs_windows_and_a_valid_noise_range():
    policy = DeCIL(box_space(2), box_space(2), unroll="filter", hidden_dim=8, n_layers=1)
    batch = super(DeCIL, policy).to_batch(_linear_demos(2, seed=0))
    with pytest.raises(HyperparameterError, match="windows of demo episodes"):
        policy.compute_loss(batch, torch.Generator().manual_seed(0))
    plain = DeCIL(box_space(2), box_space(2), hidden_dim=8, n_layers=1)
    with pytest.raises(HyperparameterError, match="unroll='filter'"):
        plain.unrolled_loss(policy.to_batch(_linear_demos(2, seed=0)), torch.Generator())
    with pytest.raises(HyperparameterError, match="unroll_noise_std_max"):
        DeCIL(box_space(2), box_space(2), unroll="filter", unroll_noise_std=2.0,
              unroll_noise_std_max=1.0)  # fmt: skip


def test_set_inference_checks_the_mode(linear_filter):
    policy = copy.deepcopy(linear_filter[0])
    with pytest.raises(HyperparameterError, match="inference"):
        policy.set_inference("kalman")
    assert policy.inference == "filter" and policy.hyperparameters.inference == "filter"


def test_filter_state_restarts_at_episode_start(filter_policy):
    policy = filter_policy
    obs = np.array([[1.0, -2.0], [0.5, 0.5]], np.float32)
    fresh, fresh_state = policy.predict(obs)
    _, state = policy.predict(obs + 3.0)
    restarted, restarted_state = policy.predict(obs, state=state, episode_start=np.ones(2, bool))
    np.testing.assert_array_equal(restarted, fresh)
    for restarted_array, fresh_array in zip(restarted_state, fresh_state, strict=True):
        np.testing.assert_array_equal(restarted_array, fresh_array)
    np.testing.assert_allclose(fresh_state[0], obs, atol=1e-5)  # x_hat_0 = o_0
    carried, carried_state = policy.predict(obs, state=state, episode_start=np.array([True, False]))
    np.testing.assert_array_equal(carried[0], fresh[0])
    # env 1 kept filtering: its state is not a fresh one
    assert not all(np.allclose(c[1], f[1]) for c, f in zip(carried_state, fresh_state, strict=True))


def test_batched_predict_matches_each_env_run_alone(filter_policy):
    policy = filter_policy
    rng = np.random.default_rng(3)
    sequence = rng.normal(size=(6, 3, 2)).astype(np.float32)
    starts = np.zeros((6, 3), bool)
    starts[0] = True
    starts[3, 1] = True
    state, batched = None, []
    for t in range(6):
        actions, state = policy.predict(sequence[t], state=state, episode_start=starts[t])
        batched.append(actions)
    for env in range(3):
        state = None
        for t in range(6):
            action, state = policy.predict(
                sequence[t, env : env + 1], state=state, episode_start=starts[t, env : env + 1]
            )
            np.testing.assert_allclose(action[0], batched[t][env], rtol=1e-5, atol=1e-6)


def test_save_load_keeps_the_mode_and_the_actions(filter_policy, tmp_path):
    policy = filter_policy
    policy.save(tmp_path / "filter.safetensors")
    loaded = load_policy(tmp_path / "filter.safetensors")
    assert loaded.inference == policy.inference
    held_out = _linear_demos(1, seed=4).observations
    np.testing.assert_array_equal(
        _run_filter(loaded, held_out)[0], _run_filter(policy, held_out)[0]
    )


def test_bad_state_is_refused(filter_policy):
    policy = filter_policy
    obs = np.zeros((2, 2), np.float32)
    _, good = policy.predict(obs)
    wrong_rows = (np.zeros((3, 2)), *good[1:])
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        policy.predict(obs, state=wrong_rows)
    with pytest.raises(ValueError, match=f"{len(good)}-tuple returned by predict, got ndarray"):
        policy.predict(obs, state=np.zeros((2, 2)))
    longer = (*good, good[0])
    with pytest.raises(ValueError, match=f"returned by predict, got a {len(longer)}-tuple"):
        policy.predict(obs, state=longer)
    with pytest.raises(ValueError, match="finite"):
        policy.predict(obs, state=(*good[:-1], np.full_like(good[-1], np.nan)))
    with pytest.raises(ValueError, match="state must hold arrays of numbers"):
        policy.predict(obs, state=(*good[:-1], np.full(good[-1].shape, "abc")))
    if policy.inference == "adaptive_filter":  # its variances and step counts are >= 0
        for name in ("noise_var", "mismatch_var", "steps"):
            index = ADAPTIVE_STATE.index(name)
            negative = tuple(-1 - a if i == index else a for i, a in enumerate(good))
            with pytest.raises(ValueError, match=f"state array {name} holds variances or counts"):
                policy.predict(obs, state=negative)
        estimate = ADAPTIVE_STATE.index("estimate")  # any value: a state in raw units
        shifted = tuple(a - 5 if i == estimate else a for i, a in enumerate(good))
        policy.predict(obs, state=shifted)
    with pytest.raises(ValueError, match=r"episode_start must have shape \(2,\)"):
        policy.predict(obs, state=good, episode_start=np.ones(5, bool))
    for wrong in (np.array(["False", "False"]), np.array([0.2, 0.0])):  # both once read as starts
        with pytest.raises(ValueError, match="episode_start must hold bools"):
            policy.predict(obs, state=good, episode_start=wrong)
    # ints and floats of 0 / 1 are what other loops pass: the same as bools
    as_bools = policy.predict(obs, state=good, episode_start=np.array([True, False]))[0]
    for same in (np.array([1, 0]), np.array([1.0, 0.0])):
        np.testing.assert_array_equal(
            policy.predict(obs, state=good, episode_start=same)[0], as_bools
        )


def test_evaluation_passes_state_and_episode_starts(linear_filter, intersection_env):
    """run_episodes hands the returned state back and flags episode starts, as SB3 does."""
    calls = []

    class Recorder:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            calls.append((state, np.array(episode_start)))
            return np.zeros((len(observation), 2), np.float32), ("s", len(calls))

    venv = DummyVecEnv([lambda: intersection_env])
    run_episodes(Recorder(), venv, n_episodes=2)
    assert calls[0][0] is None and calls[0][1].all()
    assert calls[1][0] == ("s", 1) and not calls[1][1].any()
    starts = [i for i, (_, flags) in enumerate(calls) if flags.any()]
    assert starts == [0, 20]  # 20-step episodes: the second starts after the first done


def test_the_joint_filter_feeds_d_fs_action_at_the_estimate(intersection_env, intersection_demos):
    # joint variant: d's input is [a, x_{t+1}]; in the filter update a is f's action at the
    # previous estimate (what f predicts from there), x_{t+1} the new observation
    policy = DeCIL(
        intersection_env.observation_space,
        intersection_env.action_space,
        variant="joint",
        inference="filter",
        seed=0,
        **TINY,
    )
    policy.learn_from_demos(intersection_demos, gradient_steps=20)
    estimate = policy.obs_normalizer(torch.as_tensor(intersection_demos.observations[:6]))
    obs = policy.obs_normalizer(torch.as_tensor(intersection_demos.next_observations[:6]))
    with torch.no_grad():
        expected = policy._denoise(
            estimate, torch.cat([policy.dynamics(estimate)[:, :2], obs], dim=1)
        )[:, 2:]
        from_obs = policy._denoise(estimate, torch.cat([policy.dynamics(obs)[:, :2], obs], dim=1))
        torch.testing.assert_close(policy.filter_step(estimate, obs), expected)
    assert (expected - from_obs[:, 2:]).abs().max() > 1e-4  # the test can tell them apart
