"""evaluate / evaluate_under_noise agree with hand-written loops and check their arguments."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_decil.envs import INTERSECTION_ID, IntersectionExpert
from sb3_decil.evaluation import evaluate, evaluate_under_noise, format_table, run_episodes
from sb3_decil.wrappers import ActionNoise, ObservationNoise


class TowardsGoal:
    """Deterministic policy: head for the robot goal (10, 0); works on one obs or a batch."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation, dtype=np.float64)
        direction = np.array([10.0, 0.0]) - obs[..., :2]
        action = direction / np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1.0)
        return action.astype(np.float32), state


def make_env(seed: int) -> gym.Env:
    return gym.make(INTERSECTION_ID)


def hand_written_returns(
    level, n_episodes, n_envs, seed, mode="mix", noisy_obs=True, noisy_act=True
):
    """One env at a time: sub-env i runs (n_episodes + i) // n_envs episodes, seeded seed + i;
    ``noisy_obs`` / ``noisy_act`` False: no noise wrapper on that side."""
    policy, returns = TowardsGoal(), []
    for i in range(n_envs):
        env = make_env(seed + i)
        env = ObservationNoise(env, level, mode=mode) if noisy_obs else env
        env = ActionNoise(env, level, mode=mode) if noisy_act else env
        obs, _ = env.reset(seed=seed + i)
        for _ in range((n_episodes + i) // n_envs):
            total, done = 0.0, False
            while not done:
                action, _ = policy.predict(obs)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += reward
                done = terminated or truncated
            returns.append(total)
            obs, _ = env.reset()
    return np.sort(returns)


@pytest.mark.parametrize("level", [0.0, 0.05])
def test_evaluate_under_noise_matches_hand_written_loop(level):
    rows = evaluate_under_noise(TowardsGoal(), make_env, [level], n_episodes=7, seed=3, n_envs=3)
    expected = hand_written_returns(level, n_episodes=7, n_envs=3, seed=3)
    row = rows[0]
    assert row.level == level and row.n_episodes == 7
    np.testing.assert_allclose(row.mean_return, expected.mean(), rtol=1e-6)
    np.testing.assert_allclose(row.sem_return, expected.std(ddof=1) / np.sqrt(7), rtol=1e-6)
    # Intersection reports no success: unknown, not 0
    assert np.isnan(row.success_any) and np.isnan(row.success_final)
    assert row.episodes_per_s > 0


def test_noise_lowers_the_return_and_repeats_exactly():
    levels = [0.0, 0.5]
    first = evaluate_under_noise(TowardsGoal(), make_env, levels, n_episodes=20, seed=0, n_envs=4)
    second = evaluate_under_noise(TowardsGoal(), make_env, levels, n_episodes=20, seed=0, n_envs=4)
    assert [r.mean_return for r in first] == [r.mean_return for r in second]
    assert first[1].mean_return < first[0].mean_return - 1.0


def test_each_level_equals_a_fresh_evaluation_at_that_level():
    """Sharing sub-envs across levels leaks no state from one level into the next, and gives
    what a SubprocVecEnv (fresh envs per level) gives."""
    kwargs = {"n_episodes": 6, "seed": 2, "n_envs": 3}
    together = evaluate_under_noise(TowardsGoal(), make_env, [0.3, 0.0, 0.1], **kwargs)
    alone = [evaluate_under_noise(TowardsGoal(), make_env, [lv], **kwargs)[0] for lv in (0.0, 0.1)]
    assert [r.mean_return for r in together[1:]] == [r.mean_return for r in alone]
    subproc = evaluate_under_noise(
        TowardsGoal(), make_env, [0.3, 0.0, 0.1], vec_env_cls=SubprocVecEnv, **kwargs
    )
    # SubprocVecEnv does not cast observations to the space's float32 as DummyVecEnv does
    np.testing.assert_allclose(
        [r.mean_return for r in subproc], [r.mean_return for r in together], rtol=1e-6
    )


def test_a_stochastic_expert_is_reseeded_at_every_level():
    """IntersectionExpert samples its actions: unseeded (OS entropy) two evaluations would
    differ; evaluate_under_noise seeds it, so they repeat and every level gets its stream."""
    kwargs = {"n_episodes": 4, "seed": 1, "n_envs": 2}
    first = evaluate_under_noise(IntersectionExpert(), make_env, [0.0, 0.0], **kwargs)
    second = evaluate_under_noise(IntersectionExpert(), make_env, [0.0], **kwargs)
    assert first[0].mean_return == first[1].mean_return == second[0].mean_return
    other = evaluate_under_noise(IntersectionExpert(), make_env, [0.0], **{**kwargs, "seed": 2})
    assert other[0].mean_return != first[0].mean_return


def test_gaussian_mode_and_table():
    rows = evaluate_under_noise(
        TowardsGoal(),
        make_env,
        [0.0, 0.3],
        n_episodes=4,
        seed=0,
        n_envs=2,
        obs_mode="gaussian",
        act_mode="gaussian",
    )
    expected = hand_written_returns(0.3, n_episodes=4, n_envs=2, seed=0, mode="gaussian")
    np.testing.assert_allclose(rows[1].mean_return, expected.mean(), rtol=1e-6)
    table = format_table(rows)
    assert table.count("\n") == 3 and "| 0.3 |" in table
    assert "| n/a | n/a |" in table  # Intersection reports no success


def test_success_flags_are_read_from_info():
    class SucceedsAtStep3(gym.Wrapper):
        def reset(self, **kwargs):
            self.t = 0
            return self.env.reset(**kwargs)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.t += 1
            return obs, reward, terminated, truncated, {**info, "success": self.t == 3}

    rows = evaluate_under_noise(
        TowardsGoal(), lambda s: SucceedsAtStep3(make_env(s)), [0.0], n_episodes=4, n_envs=2
    )
    assert rows[0].success_any == 1.0 and rows[0].success_final == 0.0
    assert "| 1.00 | 0.00 |" in format_table(rows)


def test_run_episodes_distributes_episodes_over_envs():
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: make_env(0) for _ in range(3)])
    venv.seed(0)
    episodes = run_episodes(TowardsGoal(), venv, n_episodes=5)
    assert len(episodes["returns"]) == 5 and set(episodes["lengths"]) == {20}


@pytest.mark.parametrize("side", ["observations", "actions"])
def test_a_mode_of_none_leaves_that_side_clean(side):
    kwargs = {"n_episodes": 4, "seed": 0, "n_envs": 2}
    modes = {"obs_mode": "gaussian", "act_mode": None}
    if side == "actions":
        modes = {"obs_mode": None, "act_mode": "gaussian"}
    row = evaluate_under_noise(TowardsGoal(), make_env, [0.3], **kwargs, **modes)[0]
    noisy = {"noisy_obs": side == "observations", "noisy_act": side == "actions"}
    expected = hand_written_returns(0.3, mode="gaussian", **noisy, **kwargs)
    np.testing.assert_allclose(row.mean_return, expected.mean(), rtol=1e-6)
    both = evaluate_under_noise(
        TowardsGoal(), make_env, [0.3], obs_mode="gaussian", act_mode="gaussian", **kwargs
    )[0]
    assert row.mean_return != both.mean_return
    # a clean side is the same as Gaussian noise of std 0 there
    zero = {"obs_std": np.zeros(4)} if side == "actions" else {"act_std": np.zeros(2)}
    zero_std = evaluate_under_noise(
        TowardsGoal(), make_env, [0.3], obs_mode="gaussian", act_mode="gaussian", **zero, **kwargs
    )[0]
    assert zero_std.mean_return == row.mean_return


def test_evaluate_matches_evaluate_under_noise_at_level_zero():
    plain = evaluate(TowardsGoal(), INTERSECTION_ID, n_episodes=6, seed=5, n_envs=3)
    noisy = evaluate_under_noise(TowardsGoal(), make_env, [0.0], n_episodes=6, seed=5, n_envs=3)
    np.testing.assert_allclose(plain.mean, noisy[0].mean_return, rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"levels": [-0.1]}, "level"),
        ({"levels": [0.1], "obs_mode": "uniform"}, "mode"),
        ({"levels": []}, "levels is empty"),
        ({"levels": [0.0], "n_episodes": 0}, "n_episodes"),
    ],
)
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        evaluate_under_noise(TowardsGoal(), make_env, **kwargs)


class CountingPolicy(TowardsGoal):
    calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        CountingPolicy.calls += 1
        return super().predict(observation, state, episode_start, deterministic)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        # a bad level last: checked before the first level runs
        ({"levels": [0.0, 0.5, 2.0]}, ValueError, "obs_mode='mix': level must be in \\[0, 1\\]"),
        (
            {"levels": [0.1], "obs_std": np.ones(4)},
            ValueError,
            "obs_std scales modes 'gaussian', 'ou' and 'outliers'",
        ),
        ({"levels": [0.1], "act_std": np.ones(2), "obs_mode": "gaussian"}, ValueError, "act_std"),
        # a std with no noise on its side is as ignored as with mix
        (
            {"levels": [0.1], "obs_mode": None, "obs_std": np.ones(4)},
            ValueError,
            "obs_std scales modes .*, but obs_mode is None",
        ),
        (
            {"levels": [0.1], "obs_mode": "gaussian", "act_mode": None, "act_std": np.ones(2)},
            ValueError,
            "act_std scales modes .*, but act_mode is None",
        ),
        ({"levels": ["1"]}, ValueError, "level must be a number, got '1'"),
        ({"levels": [True]}, ValueError, "level must be a number, got True"),
        ({"levels": 1.0}, TypeError, "levels must be a sequence"),
        ({"levels": [0.1], "n_episodes": 2.5}, TypeError, "n_episodes must be an int"),
        ({"levels": [0.1], "make_env": lambda a, b: gym.make(INTERSECTION_ID)}, TypeError, "seed"),
        ({"levels": [0.1], "make_env": 3}, TypeError, "make_env must be a Gymnasium id"),
        ({"levels": [0.1], "policy": "p"}, TypeError, "policy must have a predict method"),
    ],
)
def test_bad_arguments_raise_before_any_episode(kwargs, error, message):
    CountingPolicy.calls = 0
    arguments = {"policy": CountingPolicy(), "make_env": make_env, "n_episodes": 2, **kwargs}
    with pytest.raises(error, match=message):
        evaluate_under_noise(**arguments)
    assert CountingPolicy.calls == 0


def test_evaluate_takes_make_env_with_or_without_the_seed():
    made_with = []

    def seeded(seed: int) -> gym.Env:
        made_with.append(seed)
        return gym.make(INTERSECTION_ID)

    by_seed = evaluate(TowardsGoal(), seeded, n_episodes=6, seed=5, n_envs=3)
    assert made_with == [5, 6, 7]  # sub-env i gets seed + i, as in evaluate_under_noise
    plain = evaluate(
        TowardsGoal(), lambda: gym.make(INTERSECTION_ID), n_episodes=6, seed=5, n_envs=3
    )
    np.testing.assert_array_equal(by_seed.returns, plain.returns)
    for wrong in (lambda a, b: gym.make(INTERSECTION_ID), gym.make(INTERSECTION_ID)):
        with pytest.raises(TypeError, match="make_env must be"):
            evaluate(TowardsGoal(), wrong, n_episodes=2)


def test_evaluate_under_noise_takes_make_env_without_the_seed():
    """Sub-envs are reset with their seeds, so a factory without arguments gives the same rows
    as one taking the seed; a function of two arguments is refused before any episode."""
    seeded = evaluate_under_noise(TowardsGoal(), make_env, [0.1], n_episodes=4, seed=2, n_envs=2)
    plain = evaluate_under_noise(
        TowardsGoal(), lambda: make_env(0), [0.1], n_episodes=4, seed=2, n_envs=2
    )
    assert [(r.mean_return, r.sem_return) for r in seeded] == [
        (r.mean_return, r.sem_return) for r in plain
    ]
    with pytest.raises(TypeError, match=r"make_env\(seed\) or make_env\(\)"):
        evaluate_under_noise(TowardsGoal(), lambda a, b: make_env(0), [0.1], n_episodes=2)


def test_an_env_id_works_as_make_env():
    by_id = evaluate_under_noise(TowardsGoal(), INTERSECTION_ID, [0.1], n_episodes=4)
    by_function = evaluate_under_noise(TowardsGoal(), make_env, [0.1], n_episodes=4)
    assert (by_id[0].mean_return, by_id[0].sem_return) == (
        by_function[0].mean_return,
        by_function[0].sem_return,
    )


def test_a_vec_normalize_env_gets_a_warning_naming_the_fix(tmp_path):
    import warnings

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_decil import BC, load_policy

    venv = make_vec_env(INTERSECTION_ID, n_envs=2, seed=0)
    normalized = VecNormalize(venv)
    with pytest.warns(
        UserWarning, match="VecNormalize, but sb3_decil policies normalize their own"
    ):
        result = evaluate(TowardsGoal(), normalized, n_episodes=2)
    assert len(result.returns) == 2
    with pytest.warns(UserWarning, match="venv.venv or norm_obs=False"):
        run_episodes(TowardsGoal(), normalized, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(evaluate(TowardsGoal(), venv, n_episodes=2).returns) == 2  # raw: no warning
    policy = BC(venv.observation_space, venv.action_space, seed=0, hidden_dim=8, n_layers=1)
    policy.save(tmp_path / "bc.safetensors")
    with pytest.warns(UserWarning, match="VecNormalize"):
        load_policy(tmp_path / "bc.safetensors", env=normalized)


def test_an_env_or_vecenv_given_as_make_env_is_pointed_to_evaluate():
    venv = DummyVecEnv([lambda: gym.make(INTERSECTION_ID)])
    for wrong in (venv, gym.make(INTERSECTION_ID)):
        with pytest.raises(TypeError, match="evaluate\\(\\) and SB3's evaluate_policy run"):
            evaluate_under_noise(TowardsGoal(), wrong, [0.1], n_episodes=2)
    with pytest.raises(ValueError, match="ObservationNoise: std must be an array of numbers"):
        ObservationNoise(gym.make(INTERSECTION_ID), 1.0, mode="gaussian", std=["a"] * 4)
