"""Tests for the evaluation-noise wrappers (sb3_decil.wrappers)."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_decil  # noqa: F401  (registers sb3_decil/Intersection-v0)
from sb3_decil.wrappers import ActionNoise, ObservationNoise, sample_box

# Observation dims: bounded [-1, 3], bounded [0, 10], unbounded, bounded below by 2 only,
# bounded above by -1 only.
OBS_LOW = np.array([-1.0, 0.0, -np.inf, 2.0, -np.inf])
OBS_HIGH = np.array([3.0, 10.0, np.inf, np.inf, -1.0])
OBS_X = np.array([1.0, 4.0, 5.0, 3.0, -2.0])
# Action dims: bounded [-1, 1], bounded [0, 2], unbounded.
ACT_LOW = np.array([-1.0, 0.0, -np.inf])
ACT_HIGH = np.array([1.0, 2.0, np.inf])
ACT_X = np.array([0.5, 1.5, -0.25])

N_STEPS = 20000


def _mix_moments(x, low, high, n):
    """Expected per-dim mean and variance of (1 - n) * x + n * Box-sample."""
    mean = np.empty_like(x)
    var = np.empty_like(x)
    for i in range(x.size):
        lo_fin, hi_fin = np.isfinite(low[i]), np.isfinite(high[i])
        if lo_fin and hi_fin:
            m, v = (low[i] + high[i]) / 2, (high[i] - low[i]) ** 2 / 12
        elif lo_fin:
            m, v = low[i] + 1.0, 1.0
        elif hi_fin:
            m, v = high[i] - 1.0, 1.0
        else:
            m, v = 0.0, 1.0
        mean[i] = (1 - n) * x[i] + n * m
        var[i] = n**2 * v
    return mean, var


class ConstEnv(gym.Env):
    """Returns the constant observation OBS_X (float dtype configurable) and records actions.

    Each reset and step draws one number from the env's own np_random and reports it in info, so
    the tests can check that the wrappers leave the env's randomness alone.
    """

    metadata = {"render_modes": []}

    def __init__(self, dtype=np.float32, obs_space=None, act_space=None):
        self.observation_space = obs_space or spaces.Box(
            OBS_LOW.astype(dtype), OBS_HIGH.astype(dtype), dtype=dtype
        )
        self.action_space = act_space or spaces.Box(
            ACT_LOW.astype(np.float32), ACT_HIGH.astype(np.float32), dtype=np.float32
        )
        self.obs = OBS_X.astype(dtype)
        self.actions: list = []
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.obs.copy(), {"draw": float(self.np_random.random()), "t": 0, "seed": seed}

    def step(self, action):
        self.actions.append(action)
        self.t += 1
        info = {"draw": float(self.np_random.random()), "t": self.t}
        return self.obs.copy(), 1.0, False, self.t % 50 == 0, info


def _collect_obs(env, n_steps=N_STEPS, seed=0):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    act = np.zeros(3, dtype=np.float32)
    for _ in range(n_steps - 1):
        obs, *_ = env.step(act)
        out.append(obs)
    return np.array(out)


def _collect_actions(env, n_steps=N_STEPS, seed=0):
    env.reset(seed=seed)
    act = ACT_X.astype(np.float32)
    for _ in range(n_steps):
        env.step(act)
    return np.array(env.unwrapped.actions)


def _check_moments(samples, mean, var):
    n = samples.shape[0]
    got_mean = samples.mean(axis=0)
    got_var = samples.var(axis=0)
    se = np.sqrt(var / n)
    np.testing.assert_array_less(np.abs(got_mean - mean), 5 * se + 1e-9)
    np.testing.assert_allclose(got_var, var, rtol=0.1, atol=1e-12)


@pytest.mark.parametrize("level", [0.1, 0.5, 1.0])
def test_mix_observation_moments(level):
    env = ObservationNoise(ConstEnv(), level)
    obs = _collect_obs(env)
    assert obs.dtype == np.float32
    mean, var = _mix_moments(OBS_X, OBS_LOW, OBS_HIGH, level)
    _check_moments(obs.astype(np.float64), mean, var)
    if level == 1.0:
        # pure samples of the space: within bounds everywhere
        assert np.all(obs >= OBS_LOW.astype(np.float32))
        assert np.all(obs <= OBS_HIGH.astype(np.float32))


@pytest.mark.parametrize("level", [0.2, 0.7])
def test_mix_action_moments(level):
    env = ActionNoise(ConstEnv(), level)
    acts = _collect_actions(env)
    assert acts.dtype == np.float32
    mean, var = _mix_moments(ACT_X, ACT_LOW, ACT_HIGH, level)
    _check_moments(acts.astype(np.float64), mean, var)
    # a convex mix of an in-bounds action stays in bounds
    assert np.all(acts >= ACT_LOW.astype(np.float32)) and np.all(acts <= ACT_HIGH)


def test_gaussian_moments():
    std = np.array([0.5, 2.0, 1.0, 0.0, 3.0])
    level = 0.3
    obs = _collect_obs(ObservationNoise(ConstEnv(), level, mode="gaussian", std=std))
    _check_moments(obs.astype(np.float64), OBS_X, (level * std) ** 2)
    assert np.all(obs[:, 3] == np.float32(OBS_X[3]))  # zero std -> no noise on that dim

    acts = _collect_actions(ActionNoise(ConstEnv(), level, mode="gaussian"))
    _check_moments(acts.astype(np.float64), ACT_X, np.full(3, level**2))


def test_gaussian_level_can_exceed_one():
    env = ObservationNoise(ConstEnv(), 2.5, mode="gaussian")
    obs = _collect_obs(env, n_steps=5000)
    np.testing.assert_allclose(obs.std(axis=0), 2.5, rtol=0.1)


def test_sample_box_matches_box_sample_distribution():
    space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float64)
    rng = np.random.default_rng(0)
    samples = np.array([sample_box(space, rng) for _ in range(N_STEPS)])
    mean, var = _mix_moments(OBS_X, OBS_LOW, OBS_HIGH, 1.0)
    _check_moments(samples, mean, var)
    assert space._np_random is None  # the space's own generator was never created


@pytest.mark.parametrize("mode", ["mix", "gaussian"])
def test_level_zero_is_identity(mode):
    raw = ConstEnv()
    env = ConstEnv()
    wobs = ObservationNoise(ActionNoise(env, 0.0, mode=mode), 0.0, mode=mode)
    obs_raw, info_raw = raw.reset(seed=3)
    obs_w, info_w = wobs.reset(seed=3)
    assert obs_w.dtype == obs_raw.dtype and np.array_equal(obs_w, obs_raw)
    assert info_w == info_raw
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-1, 1, size=3).astype(np.float32)
        out_raw = raw.step(a)
        out_w = wobs.step(a)
        assert out_w[0].tobytes() == out_raw[0].tobytes()
        assert out_w[1:] == out_raw[1:]
        assert env.actions[-1] is a  # the very same action object reaches the env
    assert env.np_random.bit_generator.state == raw.np_random.bit_generator.state
    # no random numbers drawn from the wrappers' own generators either
    for w in (wobs, wobs.env):
        fresh = np.random.default_rng(np.random.SeedSequence([3, type(w)._SEED_SALT]))
        assert w.noise_rng.bit_generator.state == fresh.bit_generator.state


def test_perturb_level_zero_returns_same_object():
    w = ObservationNoise(ConstEnv(), 0.0)
    x = np.ones(5, dtype=np.float32)
    assert w.perturb(x) is x


@pytest.mark.parametrize("level", [0.0, 0.5])
def test_env_randomness_untouched(level):
    raw = ConstEnv()
    inner = ConstEnv()
    env = ObservationNoise(ActionNoise(inner, level), level)
    _, info_raw = raw.reset(seed=11)
    _, info_w = env.reset(seed=11)
    assert info_w == info_raw
    for _ in range(30):
        a = np.zeros(3, dtype=np.float32)
        assert raw.step(a)[4] == env.step(a)[4]  # info passed through, same env draws
    assert inner.np_random.bit_generator.state == raw.np_random.bit_generator.state
    assert inner.observation_space._np_random is None
    assert inner.action_space._np_random is None


def test_info_and_spaces_passed_through():
    inner = ConstEnv()
    env = ObservationNoise(ActionNoise(inner, 0.3), 0.3, mode="gaussian")
    assert env.observation_space is inner.observation_space
    assert env.action_space is inner.action_space
    _, info = env.reset(seed=5)
    assert info["seed"] == 5 and info["t"] == 0  # seed reached the inner env
    *_, info = env.step(np.zeros(3, dtype=np.float32))
    assert set(info) == {"draw", "t"} and info["t"] == 1


@pytest.mark.parametrize("cls", [ObservationNoise, ActionNoise])
@pytest.mark.parametrize("mode", ["mix", "gaussian"])
def test_seeded_runs_repeat(cls, mode):
    collect = _collect_obs if cls is ObservationNoise else _collect_actions

    def run(seed):
        return collect(cls(ConstEnv(), 0.4, mode=mode), n_steps=200, seed=seed)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_unseeded_reset_continues_stream_and_reseed_restarts():
    env = ObservationNoise(ConstEnv(), 0.5)
    first, _ = env.reset(seed=1)
    o1, *_ = env.step(np.zeros(3, dtype=np.float32))
    second, _ = env.reset()  # no seed: the stream keeps running
    assert not np.array_equal(second, first)
    again, _ = env.reset(seed=1)
    assert np.array_equal(again, first)
    assert np.array_equal(env.step(np.zeros(3, dtype=np.float32))[0], o1)


def test_unseeded_wrappers_use_fresh_entropy():
    a = ObservationNoise(ConstEnv(), 0.5)
    b = ObservationNoise(ConstEnv(), 0.5)
    assert not np.array_equal(a.reset()[0], b.reset()[0])


def test_obs_and_action_streams_differ_for_same_seed():
    # unbounded obs dim 2 and unbounded action dim 2 both use N(0, 1) noise; with the same
    # seed their streams must still differ
    obs_w = ObservationNoise(ConstEnv(), 1.0, mode="gaussian")
    act_w = ActionNoise(ConstEnv(), 1.0, mode="gaussian")
    obs = _collect_obs(obs_w, n_steps=50, seed=0).astype(np.float64) - OBS_X
    acts = _collect_actions(act_w, n_steps=50, seed=0).astype(np.float64) - ACT_X
    assert not np.allclose(obs[:, :3], acts, atol=1e-3)
    # also when stacked on the same env
    inner = ConstEnv()
    both = ObservationNoise(ActionNoise(inner, 1.0, mode="gaussian"), 1.0, mode="gaussian")
    o0, _ = both.reset(seed=0)
    both.step(ACT_X.astype(np.float32))
    noise_o = o0.astype(np.float64)[:3] - OBS_X[:3]
    noise_a = inner.actions[0].astype(np.float64) - ACT_X
    assert not np.allclose(noise_o, noise_a, atol=1e-3)


def test_float64_dtype_preserved():
    env = ObservationNoise(ConstEnv(dtype=np.float64), 0.2)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float64
    obs, *_ = env.step(np.zeros(3, dtype=np.float32))
    assert obs.dtype == np.float64
    g = ObservationNoise(ConstEnv(dtype=np.float64), 0.2, mode="gaussian")
    assert g.reset(seed=0)[0].dtype == np.float64


def test_action_dtype_is_space_dtype_even_for_float64_input():
    inner = ConstEnv()
    env = ActionNoise(inner, 0.1)
    env.reset(seed=0)
    env.step(np.zeros(3, dtype=np.float64))
    env.step([0.0, 1.0, 0.0])
    assert all(a.dtype == np.float32 for a in inner.actions)


def _vec_obs(seed):
    venv = DummyVecEnv([lambda: ObservationNoise(ActionNoise(ConstEnv(), 0.3), 0.3)] * 2)
    venv.seed(seed)
    out = [venv.reset()]
    for _ in range(120):  # crosses the sub-envs' truncation at t=50 (auto-reset without seed)
        out.append(venv.step(np.zeros((2, 3), dtype=np.float32))[0])
    venv.close()
    return np.array(out)


def test_dummy_vec_env_reproducible():
    a, b, c = _vec_obs(0), _vec_obs(0), _vec_obs(1)
    assert a.dtype == np.float32
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a[:, 0], a[:, 1])  # sub-envs seeded seed+i differ


def test_intersection_env():
    def make(level, wrap_act=True):
        env = gym.make("sb3_decil/Intersection-v0")
        if wrap_act:
            env = ActionNoise(env, level)
        return ObservationNoise(env, level)

    raw = gym.make("sb3_decil/Intersection-v0")
    clean = make(0.0)
    noisy = make(0.2, wrap_act=False)  # sensor noise only: env dynamics identical to raw
    o_raw, _ = raw.reset(seed=0)
    o_clean, _ = clean.reset(seed=0)
    o_noisy, _ = noisy.reset(seed=0)
    assert o_noisy.dtype == np.float32 and o_clean.dtype == np.float32
    assert np.array_equal(o_clean, o_raw)
    assert not np.array_equal(o_noisy, o_raw)
    assert noisy.observation_space == raw.observation_space
    assert noisy.action_space == raw.action_space
    for _ in range(10):
        a = np.array([0.3, -0.2], dtype=np.float32)
        r_raw = raw.step(a)
        r_clean = clean.step(a)
        r_noisy = noisy.step(a)
        assert np.array_equal(r_clean[0], r_raw[0]) and r_clean[1:4] == r_raw[1:4]
        assert r_noisy[0].dtype == np.float32 and np.all(np.isfinite(r_noisy[0]))
        assert r_noisy[1:4] == r_raw[1:4]  # same rewards/flags: simulator state untouched
        if r_raw[2] or r_raw[3]:
            break
    both = make(0.2)
    o, _ = both.reset(seed=1)
    o, r, *_ = both.step(np.zeros(2, dtype=np.float32))
    assert o.dtype == np.float32 and np.isfinite(r)


@pytest.mark.parametrize("cls", [ObservationNoise, ActionNoise])
def test_bad_arguments(cls):
    env = ConstEnv()
    with pytest.raises(ValueError, match=">= 0"):
        cls(env, -0.1)
    with pytest.raises(ValueError, match=">= 0"):
        cls(env, -0.1, mode="gaussian")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        cls(env, 1.5)
    with pytest.raises(ValueError, match="unknown mode 'uniform'.*'mix', 'gaussian'"):
        cls(env, 0.1, mode="uniform")
    with pytest.raises(ValueError, match="finite"):
        cls(env, float("nan"))
    with pytest.raises(ValueError, match="finite"):
        cls(env, float("inf"), mode="gaussian")
    with pytest.raises(ValueError, match="must be a number"):
        cls(env, "a lot")
    for not_a_number in ("0.5", True, np.bool_(True), np.array("0.5")):
        with pytest.raises(ValueError, match="must be a number"):
            cls(env, not_a_number)
    for scalar in (np.float32(0.5), np.array(0.5), torch.tensor(0.5)):  # numbers all the same
        assert cls(env, scalar, mode="gaussian")._level == 0.5
    with pytest.raises(ValueError, match="std has shape"):
        cls(env, 0.1, mode="gaussian", std=np.ones(4))
    with pytest.raises(ValueError, match="std must be finite"):
        shape = env.observation_space.shape if cls is ObservationNoise else env.action_space.shape
        cls(env, 0.1, mode="gaussian", std=-np.ones(shape))
    with pytest.raises(ValueError, match="std scales modes 'gaussian', 'ou', 'outliers' only"):
        cls(env, 0.1, mode="mix", std=np.ones(shape))


def test_discrete_and_integer_spaces_rejected():
    disc_obs = ConstEnv(obs_space=spaces.Discrete(3))
    with pytest.raises(ValueError, match="only Box spaces are supported"):
        ObservationNoise(disc_obs, 0.1)
    ActionNoise(disc_obs, 0.1)  # the action space is still a Box
    disc_act = ConstEnv(act_space=spaces.Discrete(4))
    with pytest.raises(ValueError, match="only Box spaces are supported"):
        ActionNoise(disc_act, 0.1)
    int_obs = ConstEnv(obs_space=spaces.Box(0, 255, shape=(5,), dtype=np.uint8))
    with pytest.raises(ValueError, match="floating-point"):
        ObservationNoise(int_obs, 0.1)


def test_wrong_shape_at_runtime():
    env = ActionNoise(ConstEnv(), 0.1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2, dtype=np.float32))


def test_wrapper_is_deepcopyable_and_attributes():
    w = ObservationNoise(ConstEnv(), 0.25, mode="gaussian", std=np.full(5, 2.0))
    assert w.level == 0.25 and w.mode == "gaussian"
    np.testing.assert_array_equal(w.std, np.full(5, 2.0))
    w.reset(seed=0)
    w2 = copy.deepcopy(w)
    assert np.array_equal(w.step(np.zeros(3, np.float32))[0], w2.step(np.zeros(3, np.float32))[0])
