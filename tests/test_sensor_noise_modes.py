"""The noise modes that are not i.i.d.: ``"ou"`` (drift) and ``"outliers"`` (spikes)."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_decil.evaluation import evaluate_under_noise
from sb3_decil.wrappers import (
    DEFAULT_OUTLIER_RATE,
    DEFAULT_OUTLIER_SCALE,
    DEFAULT_TIME_CONSTANT,
    ActionNoise,
    ObservationNoise,
)

X = np.array([1.0, -2.0, 0.5], dtype=np.float64)
STD = np.array([0.5, 2.0, 0.0])


class _Constant(gym.Env):
    """Observes the constant X (float64: no float32 rounding in the statistics), never ends."""

    observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return X.copy(), {}

    def step(self, action):
        return X.copy(), 0.0, False, False, {}


def _noise(env: gym.Env, n_steps: int, seed: int = 0) -> np.ndarray:
    """(n_steps, 3) observation minus X over one long episode."""
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(n_steps - 1):
        out.append(env.step(np.zeros(1, np.float32))[0])
    return np.asarray(out) - X


def _lag1(series: np.ndarray) -> float:
    centred = series - series.mean()
    return float(np.dot(centred[1:], centred[:-1]) / np.dot(centred, centred))


@pytest.mark.parametrize("tau", [DEFAULT_TIME_CONSTANT, 3.0])
def test_ou_noise_has_the_stated_std_and_autocorrelation(tau):
    level, n = 1.5, 100_000
    env = ObservationNoise(_Constant(), level, mode="ou", std=STD, time_constant=tau)
    assert env.time_constant == tau and env.outlier_rate is None
    noise = _noise(env, n)
    rho = math.exp(-1.0 / tau)
    # an AR(1) series of n steps holds about n (1 - rho^2) / (1 + rho^2) independent samples
    effective = n * (1 - rho**2) / (1 + rho**2)
    for dim in (0, 1):
        expected = level * STD[dim]
        assert noise[:, dim].std() == pytest.approx(expected, rel=5 * math.sqrt(0.5 / effective))
        assert _lag1(noise[:, dim]) == pytest.approx(rho, abs=5 * (1 - rho**2) / math.sqrt(n))
    assert np.all(noise[:, 2] == 0.0)  # a dim of scale 0 stays exact
    lag1 = np.corrcoef(noise[1:, 0], noise[:-1, 1])[0, 1]
    assert abs(lag1) < 0.05  # dims drift independently


def test_ou_noise_restarts_at_reset_from_its_stationary_law():
    # a time constant far beyond an episode: z barely moves within one, so each episode's
    # first reading is its draw from N(0, 1), independent across episodes
    env = ObservationNoise(_Constant(), 1.0, mode="ou", std=np.ones(3), time_constant=1e6)
    env.reset(seed=0)
    starts, ends = [], []
    for _ in range(2000):
        starts.append(env.reset()[0] - X)
        for _ in range(3):
            last = env.step(np.zeros(1, np.float32))[0]
        ends.append(last - X)
    starts, ends = np.asarray(starts), np.asarray(ends)
    np.testing.assert_allclose(ends, starts, atol=0.05)  # within an episode: one drift
    np.testing.assert_allclose(starts.std(axis=0), 1.0, rtol=0.08)
    assert abs(np.corrcoef(starts[1:, 0], starts[:-1, 0])[0, 1]) < 0.1  # restarted per episode


def test_outliers_hit_the_stated_share_of_readings_with_the_stated_error():
    level, n = 2.0, 40_000
    env = ObservationNoise(_Constant(), level, mode="outliers", std=STD)
    assert (env.outlier_rate, env.outlier_scale) == (DEFAULT_OUTLIER_RATE, DEFAULT_OUTLIER_SCALE)
    noise = _noise(env, n)
    for dim in (0, 1):
        hit = noise[:, dim] != 0.0
        p = DEFAULT_OUTLIER_RATE
        assert abs(hit.mean() - p) < 4 * math.sqrt(p * (1 - p) / n)  # binomial tolerance
        np.testing.assert_allclose(
            np.abs(noise[hit, dim]), DEFAULT_OUTLIER_SCALE * level * STD[dim], rtol=1e-12
        )
        positive = (noise[hit, dim] > 0).mean()
        assert abs(positive - 0.5) < 4 * math.sqrt(0.25 / hit.sum())
    assert np.all(noise[:, 2] == 0.0)
    hits = noise[:, :2] != 0.0
    both = (hits[:, 0] & hits[:, 1]).mean()
    assert both == pytest.approx(DEFAULT_OUTLIER_RATE**2, abs=4 * math.sqrt(1e-3 / n))


def test_outliers_rate_and_scale_are_settable():
    env = ObservationNoise(
        _Constant(), 1.0, mode="outliers", std=np.ones(3), outlier_rate=0.5, outlier_scale=2.0
    )
    noise = _noise(env, 4000)
    assert set(np.unique(np.abs(noise))) == {0.0, 2.0}
    assert (noise != 0).mean() == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize("mode", ["ou", "outliers"])
@pytest.mark.parametrize("cls", [ObservationNoise, ActionNoise])
def test_the_same_seed_gives_the_same_noise_and_another_seed_other_noise(mode, cls):
    def draws(seed):
        env = cls(
            _Constant(), 1.0, mode=mode, **({"outlier_rate": 0.3} if mode == "outliers" else {})
        )
        if cls is ObservationNoise:
            return _noise(env, 200, seed=seed)
        env.reset(seed=seed)
        return np.asarray([env.perturb(np.zeros(1, np.float32)) for _ in range(200)])

    first, again, other = draws(7), draws(7), draws(8)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert np.any(first != 0)


@pytest.mark.parametrize("mode", ["ou", "outliers"])
def test_level_zero_draws_nothing(mode):
    env = ObservationNoise(_Constant(), 0.0, mode=mode)
    state = env.noise_rng.bit_generator.state
    assert np.all(_noise(env, 50, seed=None) == 0.0)
    assert env.noise_rng.bit_generator.state == state


def test_the_gaussian_mode_draws_as_before():
    # the i.i.d. mode is the stream it was: obs + level * std * standard_normal per step
    env = ObservationNoise(_Constant(), 0.7, mode="gaussian", std=STD)
    noise = _noise(env, 5, seed=3)
    rng = np.random.default_rng(np.random.SeedSequence([3, 0x6F6273]))
    expected = np.asarray([0.7 * (STD * rng.standard_normal(3)) for _ in range(5)])
    np.testing.assert_array_equal(noise, (X + expected) - X)


def test_mode_settings_are_checked_and_named():
    env = _Constant()
    with pytest.raises(ValueError, match="time_constant sets mode 'ou' only; mode 'gaussian'"):
        ObservationNoise(env, 1.0, mode="gaussian", time_constant=5.0)
    with pytest.raises(ValueError, match="outlier_rate sets mode 'outliers' only"):
        ObservationNoise(env, 1.0, mode="ou", outlier_rate=0.1)
    with pytest.raises(ValueError, match="outlier_scale sets mode 'outliers' only"):
        ActionNoise(env, 0.5, mode="mix", outlier_scale=3.0)
    for bad in (0.0, -1.0, float("inf"), float("nan"), "10", True):
        with pytest.raises(ValueError, match="time_constant must be"):
            ObservationNoise(env, 1.0, mode="ou", time_constant=bad)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=r"outlier_rate must be a finite number > 0 and <= 1"):
            ObservationNoise(env, 1.0, mode="outliers", outlier_rate=bad)
    with pytest.raises(ValueError, match="outlier_scale must be a finite number > 0"):
        ObservationNoise(env, 1.0, mode="outliers", outlier_scale=0.0)
    with pytest.raises(ValueError, match="level must be >= 0"):
        ObservationNoise(env, -1.0, mode="ou")
    with pytest.raises(ValueError, match="std scales modes 'gaussian', 'ou', 'outliers' only"):
        ObservationNoise(env, 0.5, mode="mix", std=np.ones(3))


class _Drifting(gym.Env):
    """A 1-D env whose reward is minus the observed value: noise on the observation shows."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), 0.0, False, self.t == 20, {}


class _Recorder:
    """A policy recording what it observes."""

    def __init__(self):
        self.seen = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.seen.append(np.array(observation))
        return np.zeros((len(observation), 1), np.float32), state


@pytest.mark.parametrize("mode", ["ou", "outliers"])
def test_evaluate_under_noise_takes_the_new_modes_with_a_per_dim_std(mode):
    def run():
        recorder = _Recorder()
        evaluate_under_noise(
            recorder, lambda seed: _Drifting(), [2.0], n_episodes=4, n_envs=2,
            obs_mode=mode, act_mode=None, obs_std=np.array([0.5]),
        )  # fmt: skip
        return np.concatenate(recorder.seen)

    seen, again = run(), run()
    np.testing.assert_array_equal(seen, again)
    assert np.any(seen != 0)
    if mode == "outliers":
        assert set(np.unique(np.abs(seen))) <= {0.0, np.float32(DEFAULT_OUTLIER_SCALE * 2 * 0.5)}
    with pytest.raises(
        ValueError,
        match="obs_std scales modes 'gaussian', 'ou' and 'outliers', but obs_mode is 'mix'",
    ):
        evaluate_under_noise(
            _Recorder(), lambda seed: _Drifting(), [0.5], obs_mode="mix", obs_std=np.ones(1)
        )


def test_evaluate_under_noise_passes_the_drift_and_outlier_settings_on():
    def seen(mode, **options):
        recorder = _Recorder()
        evaluate_under_noise(
            recorder, lambda seed: _Drifting(), [2.0], n_episodes=2, n_envs=1,
            obs_mode=mode, act_mode=None, obs_std=np.array([0.5]), obs_noise_options=options,
        )  # fmt: skip
        return np.concatenate(recorder.seen)

    assert set(np.unique(np.abs(seen("outliers", outlier_scale=3.0)))) <= {0.0, 3.0}
    assert np.mean(seen("outliers", outlier_rate=0.5) != 0) > 0.3  # the default rate is 3%
    slow, fast = seen("ou", time_constant=50.0)[:, 0], seen("ou", time_constant=1.0)[:, 0]
    assert np.mean(np.abs(np.diff(slow))) < 0.5 * np.mean(np.abs(np.diff(fast)))
    for options, error, match in (
        ({"time_constant": 5.0}, ValueError, "time_constant sets mode 'ou' only"),
        ({"outlier_rate": 2.0}, ValueError, "outlier_rate must be"),
        ({"rate": 0.1}, TypeError, r"unknown settings \['rate'\]"),
        ([("outlier_rate", 0.1)], TypeError, "obs_noise_options must be a dict"),
    ):
        with pytest.raises(error, match=match):
            evaluate_under_noise(
                _Recorder(), lambda seed: _Drifting(), [1.0], obs_mode="outliers",
                act_mode=None, obs_noise_options=options,
            )  # fmt: skip


def test_a_scaled_sensor_mode_with_the_default_mix_actuator_noise_warns():
    with pytest.warns(UserWarning, match="act_mode='mix' \\(the default\\) also replaces"):
        evaluate_under_noise(
            _Recorder(), lambda seed: _Drifting(), [0.5], n_episodes=1, obs_mode="gaussian"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate_under_noise(
            _Recorder(), lambda seed: _Drifting(), [0.5], n_episodes=1, obs_mode="gaussian",
            act_mode=None,
        )  # fmt: skip
