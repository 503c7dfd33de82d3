"""Tests of the Intersection environment, its demonstrator and the robot expert."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from benchmarks.reference.intersection import reference_boltzmann_action
from sb3_decil import IntersectionExpert
from sb3_decil.envs import IntersectionEnv, register_envs
from sb3_decil.envs.intersection import (
    HUMAN_GOAL,
    ROBOT_GOAL,
    boltzmann_actions,
    intersection_step_cost,
)

register_envs()
ENV_ID = "sb3_decil/Intersection-v0"

# gymnasium always warns about the (requested) unbounded observation space; nothing else may warn.
_ALLOWED_WARNINGS = ("infinity",)


def _make(**kwargs):
    return gymnasium.make(ENV_ID, **kwargs)


def _rollout(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        observations.append(obs)
        rewards.append(r)
        infos.append(info)
    return np.array(observations), np.array(rewards), infos


def test_register_envs_idempotent():
    register_envs()
    register_envs()
    assert ENV_ID in gymnasium.registry
    assert gymnasium.registry[ENV_ID].max_episode_steps is None


@pytest.mark.parametrize("kwargs", [{}, {"human": "self_centered"}, {"start": "shifted"}])
def test_check_env(kwargs):
    env = _make(**kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    unexpected = [
        str(w.message) for w in caught if not any(s in str(w.message) for s in _ALLOWED_WARNINGS)
    ]
    assert unexpected == []
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32


def test_seeded_reset_reproduces_episode():
    env = _make()
    actions = np.random.default_rng(0).uniform(-1.5, 1.5, size=(20, 2))
    obs1, rew1, info1 = _rollout(env, actions, seed=123)
    # play something else in between to perturb the generator state
    _rollout(env, actions[::-1], seed=None)
    obs2, rew2, info2 = _rollout(_make(), actions, seed=123)
    obs3, rew3, _ = _rollout(env, actions, seed=123)
    np.testing.assert_array_equal(obs1, obs2)
    np.testing.assert_array_equal(obs1, obs3)
    np.testing.assert_array_equal(rew1, rew2)
    np.testing.assert_array_equal(rew1, rew3)
    for a, b in zip(info1, info2, strict=True):
        np.testing.assert_array_equal(a["human_action"], b["human_action"])
    obs_other, _, _ = _rollout(env, actions, seed=124)
    assert not np.array_equal(obs1, obs_other)


def test_reward_is_negative_step_cost_and_telescopes():
    env = _make()
    expert = IntersectionExpert(seed=1)
    obs, _ = env.reset(seed=7)
    x0 = obs[:2].astype(np.float64)
    total_reward, avoid_sum = 0.0, 0.0
    for _ in range(20):
        x, y = obs[:2].astype(np.float64), obs[2:].astype(np.float64)
        action = expert(obs) * 1.3  # some actions leave the unit disk -> clipped
        obs, reward, _, _, info = env.step(action)
        u = info["robot_action"]
        assert np.linalg.norm(u) <= 1.0 + 1e-12
        expected = -float(intersection_step_cost(x, u, y, ROBOT_GOAL))
        assert reward == pytest.approx(expected, abs=1e-5)  # obs are float32, state float64
        assert info["cost"] == pytest.approx(-reward)
        np.testing.assert_allclose(obs[2:], y + info["human_action"], atol=1e-5)
        total_reward += reward
        avoid_sum += np.linalg.norm(x - y) - np.linalg.norm(x + u - y)
    x20 = obs[:2].astype(np.float64)
    goal_sum = np.linalg.norm(x0 - ROBOT_GOAL) - np.linalg.norm(x20 - ROBOT_GOAL)
    # -total cost = sum of goal progress terms - 0.75 * sum of avoid terms
    assert total_reward == pytest.approx(goal_sum - 0.75 * avoid_sum, abs=1e-4)


def test_step_cost_vectorized():
    rng = np.random.default_rng(0)
    x, u, y = rng.normal(size=(3, 5, 7, 2))
    c = intersection_step_cost(x, u, y, ROBOT_GOAL)
    assert c.shape == (5, 7)
    i, j = 3, 4
    ref = (
        np.linalg.norm(x[i, j] + u[i, j] - ROBOT_GOAL)
        - np.linalg.norm(x[i, j] - ROBOT_GOAL)
        + 0.75 * (np.linalg.norm(x[i, j] - y[i, j]) - np.linalg.norm(x[i, j] + u[i, j] - y[i, j]))
    )
    assert c[i, j] == pytest.approx(ref)


def test_action_clipped_to_unit_norm():
    env = _make()
    obs, _ = env.reset(seed=3)
    new_obs, _, _, _, info = env.step(np.array([3.0, 4.0], dtype=np.float32))
    np.testing.assert_allclose(new_obs[:2] - obs[:2], [0.6, 0.8], atol=1e-5)
    np.testing.assert_allclose(info["robot_action"], [0.6, 0.8])
    # small actions are left alone
    obs = new_obs
    new_obs, _, _, _, _ = env.step(np.array([0.1, -0.2]))
    np.testing.assert_allclose(new_obs[:2] - obs[:2], [0.1, -0.2], atol=1e-5)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [1.0, 2.0, 3.0], [[1.0, 0.0]]])
def test_invalid_actions_raise(bad):
    env = _make()
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.unwrapped.step(np.array(bad))


def test_truncates_after_exactly_horizon_steps():
    for horizon in (20, 5):
        env = _make(horizon=horizon)
        env.reset(seed=0)
        for t in range(1, horizon + 1):
            _, _, terminated, truncated, _ = env.step(np.zeros(2))
            assert terminated is False
            assert truncated is (t == horizon)
    env = IntersectionEnv()
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.zeros(2))
    with pytest.raises(RuntimeError):
        env.step(np.zeros(2))


def test_self_centered_human_ignores_robot():
    results = {}
    for human in ("self_centered", "boltzmann"):
        human_actions = []
        for robot_pos in ([-3.0, 0.0], [5.0, -4.5]):
            env = IntersectionEnv(human=human)
            opts = {"robot_position": robot_pos, "human_position": [5.0, -5.0]}
            env.reset(seed=11, options=opts)
            _, _, _, _, info = env.step(np.zeros(2))
            human_actions.append(info["human_action"])
        results[human] = human_actions
    np.testing.assert_array_equal(*results["self_centered"])
    # sanity: the Boltzmann human does react to a robot right next to it
    assert not np.array_equal(*results["boltzmann"])
    # same at the function level: the other car is irrelevant when avoid_weight=0
    y = np.tile([2.0, -3.0], (50, 1))
    a = boltzmann_actions(y, None, HUMAN_GOAL, np.random.default_rng(5))
    b = boltzmann_actions(
        y, np.tile([2.5, -2.5], (50, 1)), HUMAN_GOAL, np.random.default_rng(5), avoid_weight=0.0
    )
    np.testing.assert_array_equal(a, b)


def test_start_regions():
    default, shifted = IntersectionEnv(), IntersectionEnv(start="shifted")
    xs_d, ys_d, xs_s = [], [], []
    for s in range(400):
        o, _ = default.reset(seed=s)
        xs_d.append(o[:2])
        ys_d.append(o[2:])
        xs_s.append(shifted.reset(seed=s)[0][:2])
    xs_d, ys_d, xs_s = map(np.array, (xs_d, ys_d, xs_s))
    assert np.all((xs_d[:, 0] >= -10) & (xs_d[:, 0] <= 0) & (np.abs(xs_d[:, 1]) <= 10))
    assert np.all((np.abs(ys_d[:, 0]) <= 10) & (ys_d[:, 1] >= -10) & (ys_d[:, 1] <= 0))
    assert np.all((xs_s[:, 0] >= -10) & (xs_s[:, 0] <= 0))
    assert np.all((np.abs(xs_s[:, 1]) >= 10) & (np.abs(xs_s[:, 1]) <= 15))
    upper = np.mean(xs_s[:, 1] > 0)
    assert 0.4 < upper < 0.6


@pytest.mark.parametrize(
    "kwargs",
    [{"human": "robot"}, {"start": "far"}, {"horizon": 0}, {"n_candidates": 0}],
)
def test_invalid_kwargs_raise(kwargs):
    with pytest.raises(ValueError) as err:
        IntersectionEnv(**kwargs)
    if "human" in kwargs:
        assert "boltzmann" in str(err.value) and "self_centered" in str(err.value)
    if "start" in kwargs:
        assert "default" in str(err.value) and "shifted" in str(err.value)


def test_boltzmann_picks_min_cost_candidate_for_large_beta():
    # Rebuild the candidates from the same seed and check the (near-)argmin is selected.
    x = np.array([[-3.0, 1.0], [2.0, -2.0], [0.0, 0.0]])
    o = np.array([[-2.5, 0.5], [3.0, -1.0], [5.0, 5.0]])
    out = boltzmann_actions(x, o, ROBOT_GOAL, np.random.default_rng(9), beta=1e7, n_candidates=30)
    cand = np.random.default_rng(9).uniform(-1.0, 1.0, size=(3, 30, 2))
    for b in range(3):
        best, best_cost = None, np.inf
        for u in cand[b]:
            if np.linalg.norm(u) > 1:
                u = u / np.linalg.norm(u)
            c = intersection_step_cost(x[b], u, o[b], ROBOT_GOAL)
            if c < best_cost:
                best, best_cost = u, c
        np.testing.assert_allclose(out[b], best)


def test_boltzmann_matches_reference_statistically():
    x, o, g = np.array([-1.0, 0.0]), np.array([0.0, -0.8]), ROBOT_GOAL
    rng = np.random.default_rng(2024)
    ref = np.array([reference_boltzmann_action(x, o, g, rng) for _ in range(1000)])
    vec = boltzmann_actions(np.tile(x, (20000, 1)), o, g, np.random.default_rng(7))
    assert vec.shape == (20000, 2) and vec.dtype == np.float64
    assert np.all(np.linalg.norm(vec, axis=1) <= 1 + 1e-12)
    # std per component ~0.13 -> standard error of the reference mean ~0.004
    np.testing.assert_allclose(vec.mean(0), ref.mean(0), atol=0.025)
    np.testing.assert_allclose(vec.std(0), ref.std(0), atol=0.025)
    # the avoidance term matters here (non-vacuous comparison)
    goal_only = boltzmann_actions(np.tile(x, (20000, 1)), None, g, np.random.default_rng(7))
    assert np.abs(goal_only.mean(0) - ref.mean(0)).max() > 0.2


def test_boltzmann_shapes_and_broadcast():
    rng = np.random.default_rng(0)
    single = boltzmann_actions(np.array([1.0, 2.0]), np.array([0.0, 0.0]), ROBOT_GOAL, rng)
    assert single.shape == (2,)
    batch = boltzmann_actions(
        rng.normal(size=(8, 2)), rng.normal(size=(8, 2)), np.tile(ROBOT_GOAL, (8, 1)), rng
    )
    assert batch.shape == (8, 2)
    with pytest.raises(ValueError):
        boltzmann_actions(np.zeros((4, 3)), None, ROBOT_GOAL, rng)


def test_expert_batch_and_single():
    expert = IntersectionExpert(seed=0)
    obs = np.random.default_rng(1).uniform(-10, 10, size=(64, 4)).astype(np.float32)
    actions = expert(obs)
    assert actions.shape == (64, 2) and actions.dtype == np.float32
    assert np.all(np.linalg.norm(actions, axis=1) <= 1 + 1e-6)
    single = expert(obs[0].astype(np.float16))
    assert single.shape == (2,) and single.dtype == np.float32
    with pytest.raises(ValueError, match="shape"):
        expert(np.zeros((3, 5)))
    # seeding reproduces
    expert.seed(3)
    a = expert(obs)
    expert.seed(3)
    np.testing.assert_array_equal(a, expert(obs))
    pred, state = expert.predict(obs, deterministic=True)
    assert state is None and pred.shape == (64, 2)


def test_expert_with_sb3_evaluate_policy():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    venv = make_vec_env(ENV_ID, n_envs=4, seed=0)
    expert = IntersectionExpert(seed=0)
    returns, lengths = evaluate_policy(expert, venv, n_eval_episodes=8, return_episode_rewards=True)
    assert len(returns) == 8 and all(n == 20 for n in lengths)
    # the demonstrator makes clear progress to its goal (paper-scale returns ~ 15)
    assert np.mean(returns) > 8.0


def test_render_rgb_array():
    env = _make(render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    assert IntersectionEnv().render() is None
    with pytest.raises(ValueError):
        IntersectionEnv(render_mode="human")


@pytest.mark.parametrize("with_other", [True, False])
def test_boltzmann_matches_reference_draw_for_draw(with_other):
    # Both implementations consume the generator identically (candidates, then one uniform
    # for the inverse-CDF choice), so under the same seed they pick the same candidate up to
    # floating-point ties at a CDF boundary (allow one in 300).
    r = np.random.default_rng(0)
    mismatches = 0
    for s in range(300):
        x = r.uniform(-10, 10, 2)
        o = x + r.normal(size=2) if with_other else None
        a = reference_boltzmann_action(x, o, ROBOT_GOAL, np.random.default_rng(s))
        b = boltzmann_actions(x, o, ROBOT_GOAL, np.random.default_rng(s))
        mismatches += not np.allclose(a, b, atol=1e-12)
    assert mismatches <= 1


def test_env_humans_move_like_the_reference_demonstrator_of_the_paper():
    """The env's default human (and the robot expert) use the paper's beta = 20 and 100
    candidates: the human's mean progress towards its goal in the env matches the reference
    demonstrator's at the same states (a beta of 2 moves it ~3x less)."""
    from sb3_decil.envs.intersection import HUMAN_GOAL

    env = IntersectionEnv()
    assert (env.beta, env.n_candidates) == (20.0, 100)
    assert (IntersectionExpert().beta, IntersectionExpert().n_candidates) == (20.0, 100)
    expert, rng = IntersectionExpert(seed=0), np.random.default_rng(1)

    def progress(y, y_next):
        return np.linalg.norm(y - HUMAN_GOAL) - np.linalg.norm(y_next - HUMAN_GOAL)

    in_env, reference = [], []
    for episode in range(15):
        obs, _ = env.reset(seed=episode)
        done = False
        while not done:
            x, y = obs[:2].astype(np.float64), obs[2:].astype(np.float64)
            u = reference_boltzmann_action(y, x, HUMAN_GOAL, rng)
            reference.append(progress(y, y + u))
            obs, _, terminated, truncated, _ = env.step(expert(obs))
            in_env.append(progress(y, obs[2:].astype(np.float64)))
            done = terminated or truncated
    in_env, reference = np.array(in_env), np.array(reference)
    se = np.sqrt(in_env.var() / len(in_env) + reference.var() / len(reference))
    assert abs(in_env.mean() - reference.mean()) < 4 * se, (in_env.mean(), reference.mean(), se)


def test_the_0_1_import_path_of_the_expert_still_works():
    from sb3_decil.experts import IntersectionExpert as OldLocation

    assert OldLocation is IntersectionExpert
