"""Tests of the MetaWorld v3 envs, scripted experts and demo collection (needs [metaworld])."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("metaworld")

from metaworld.wrappers import RandomTaskSelectWrapper  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402

from sb3_decil.data import collect  # noqa: E402
from sb3_decil.data.demos import Demos  # noqa: E402
from sb3_decil.envs import metaworld as mw  # noqa: E402

pytestmark = pytest.mark.metaworld

TASK = "drawer-close-v3"
N_DEMOS = 2


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def demos(demo_dir):
    return mw.collect_metaworld_demos(TASK, N_DEMOS, seed=0, data_dir=demo_dir)


def test_obs_float32_and_truncation_at_500():
    env = mw.make_metaworld_env(TASK, seed=0)
    assert env.observation_space.shape == (39,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.shape == (4,)
    # The goal is observed: its bounds are the task's goal space, not [0, 0].
    assert np.all(env.observation_space.high[-3:] > env.observation_space.low[-3:])
    obs, _ = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (39,)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert obs.dtype == np.float32 and obs.shape == (39,)
        assert env.observation_space.contains(obs)
        assert 0.0 <= reward <= 10.0 and "success" in info
        assert not terminated
        if truncated:
            break
        assert steps < 500
    assert steps == 500


def test_make_seed_fixes_resets_and_task_is_redrawn():
    a, b, c = (mw.make_metaworld_env(TASK, seed=s) for s in (5, 5, 6))
    first_a, first_b, first_c = a.reset()[0], b.reset()[0], c.reset()[0]
    np.testing.assert_array_equal(first_a, first_b)
    assert not np.array_equal(first_a, first_c)
    # Every reset draws a new object/goal configuration, reproducibly per make-seed.
    second_a, second_b = a.reset()[0], b.reset()[0]
    np.testing.assert_array_equal(second_a, second_b)
    assert not np.array_equal(first_a[-3:], second_a[-3:])
    # ... from the continuous reset distribution, not from MT1's 50 pre-sampled tasks.
    selector = mw._find_wrapper(a, RandomTaskSelectWrapper)
    fixed = np.array([pickle.loads(task.data)["rand_vec"] for task in selector.tasks])
    assert len(fixed) == 50
    assert not np.any(np.all(np.isclose(fixed, a.unwrapped._last_rand_vec), axis=1))
    # A reset seed (ignored by MetaWorld itself) reseeds the env.
    np.testing.assert_array_equal(a.reset(seed=6)[0], first_c)
    np.testing.assert_array_equal(a.reset(seed=11)[0], b.reset(seed=11)[0])


def test_expert_succeeds_on_every_demo(demos):
    assert demos.n_episodes == N_DEMOS
    assert len(demos) == N_DEMOS * 500
    assert demos.observations.shape == (N_DEMOS * 500, 39)
    assert demos.actions.shape == (N_DEMOS * 500, 4)
    assert demos.actions.dtype == np.float32
    assert np.all(np.abs(demos.actions) <= 1.0)
    assert demos.rewards is not None and demos.successes is not None
    assert demos.successes.dtype == bool
    for episode in range(N_DEMOS):
        rows = demos.episode_index == episode
        assert demos.successes[rows].any()
        assert demos.successes[rows][-1]  # drawer-close stays solved
    assert np.all(demos.episode_returns() > 4000)


def test_demos_are_reproducible(demos):
    # Attempt 0 of seed 0 is the first episode of the fixture's demos.
    again = mw.collect_metaworld_demos(TASK, 1, seed=0, cache=False)
    first = demos.select_episodes([0])
    np.testing.assert_array_equal(again.observations, first.observations)
    np.testing.assert_array_equal(again.actions, first.actions)
    np.testing.assert_array_equal(again.successes, first.successes)


def test_cache_is_written_and_reused(demos, demo_dir, monkeypatch):
    path = demo_dir / "metaworld" / f"{TASK}_n{N_DEMOS}_seed0.npz"
    assert path.is_file()
    assert path == mw.demo_cache_path(TASK, N_DEMOS, 0, demo_dir)

    def boom(*args, **kwargs):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(mw, "metaworld_expert", boom)
    monkeypatch.setattr(mw, "make_metaworld_env", boom)
    loaded = mw.collect_metaworld_demos(TASK, N_DEMOS, seed=0, data_dir=demo_dir)
    np.testing.assert_array_equal(loaded.observations, demos.observations)
    np.testing.assert_array_equal(loaded.successes, demos.successes)
    np.testing.assert_array_equal(loaded.rewards, demos.rewards)
    # the registered id, which gymnasium.make (and sb3-decil train on these demos) accepts
    assert demos.env_id == loaded.env_id == "sb3_decil/MetaWorld-" + TASK
    assert Demos.load(next(demo_dir.rglob("*.npz"))).env_id == demos.env_id  # the cache too


def test_gives_up_when_the_expert_keeps_failing(tmp_path, monkeypatch):
    made = []

    class FakeEnv:
        def close(self):
            pass

    def fake_make(task, seed, max_episode_steps=500):
        made.append(seed)
        return FakeEnv()

    def failing_rollout(env, expert, seed=None):
        return {
            "observations": np.zeros((4, 39), np.float32),
            "actions": np.zeros((3, 4), np.float32),
            "rewards": np.zeros(3, np.float32),
            "successes": np.zeros(3, bool),
        }

    monkeypatch.setattr(mw, "make_metaworld_env", fake_make)
    monkeypatch.setattr(collect, "rollout_episode", failing_rollout)
    with pytest.raises(RuntimeError, match="succeeded in only 0 of 6"):
        mw.collect_metaworld_demos(TASK, 2, seed=1, data_dir=tmp_path)
    assert len(set(made)) == 6  # one distinct make-seed per attempt
    assert not any(tmp_path.rglob("*.npz"))
    kept = mw.collect_metaworld_demos(TASK, 2, seed=1, data_dir=tmp_path, only_successful=False)
    assert kept.n_episodes == 2 and not kept.successes.any()
    assert mw.demo_cache_path(TASK, 2, 1, tmp_path, only_successful=False).is_file()


def test_unknown_task_raises():
    for call in (
        lambda: mw.make_metaworld_env("drawer-closed-v3", seed=0),
        lambda: mw.make_metaworld_vec_env("drawer-closed-v3", 2, seed=0),
        lambda: mw.metaworld_expert("drawer-closed-v3"),
        lambda: mw.collect_metaworld_demos("drawer-closed-v3", 1, seed=0, cache=False),
    ):
        with pytest.raises(ValueError, match="drawer-close-v3"):
            call()
    assert len(mw.metaworld_task_names()) == 50


@pytest.mark.parametrize("seed", [None, -1, 2**32, 1.5, "3", True])
def test_a_make_seed_outside_the_rng_range_is_named(seed):
    import gymnasium as gym

    for call in (
        lambda: mw.make_metaworld_env("drawer-close-v3", seed=seed),
        lambda: gym.make("sb3_decil/MetaWorld-drawer-close-v3", seed=seed),
        lambda: mw.make_metaworld_vec_env("drawer-close-v3", 1, seed),
    ):
        with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*32\)"):
            call()
    with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*32\)"):
        mw.make_metaworld_vec_env("drawer-close-v3", 2, 2**32 - 1)  # its second sub-env


@pytest.mark.parametrize("n_episodes", [1.5, "2", 0])
def test_bad_episode_counts_are_refused_before_a_cache_file_is_named(tmp_path, n_episodes):
    with pytest.raises(ValueError, match="n_episodes must be an int >= 1"):
        mw.collect_metaworld_demos("drawer-close-v3", n_episodes, seed=0, data_dir=tmp_path)
    assert not any(tmp_path.rglob("*.npz"))


def test_vec_env_sub_envs_get_distinct_seeds():
    vec_env = mw.make_metaworld_vec_env(TASK, n_envs=2, seed=10)
    assert all(isinstance(env, Monitor) for env in vec_env.envs)
    obs = vec_env.reset()
    assert obs.shape == (2, 39) and obs.dtype == np.float32
    assert not np.array_equal(obs[0], obs[1])
    np.testing.assert_array_equal(obs[1], mw.make_metaworld_env(TASK, seed=11).reset()[0])
    vec_env.close()


@pytest.mark.parametrize("task", ["button-press-topdown-v3", "coffee-pull-v3"])
def test_expert_for_other_tasks(task):
    expert = mw.metaworld_expert(task)
    env = mw.make_metaworld_env(task, seed=0)
    obs, _ = env.reset()
    observations = []
    for _ in range(5):
        action = expert(obs)
        assert action.shape == (4,) and action.dtype == np.float32
        assert np.all(np.abs(action) <= 1.0)
        observations.append(obs)
        obs, *_ = env.step(action)
    batch = np.stack(observations)
    actions = expert(batch)
    assert actions.shape == (5, 4) and actions.dtype == np.float32
    np.testing.assert_array_equal(actions, np.stack([expert(o) for o in batch]))


def test_policy_lookup_by_name(monkeypatch):
    import metaworld.policies as policies

    # Without MetaWorld's own map, names are matched from the class names (irregular too).
    monkeypatch.setattr(policies, "ENV_POLICY_MAP", {})
    assert mw._policy_class("drawer-close-v3") is policies.SawyerDrawerCloseV3Policy
    assert mw._policy_class("peg-insert-side-v3") is policies.SawyerPegInsertionSideV3Policy
    with pytest.raises(ValueError, match="no scripted policy"):
        mw._policy_class("not-a-task-v3")


def test_successes_round_trip_through_save_load_and_split(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [
        {
            "observations": rng.normal(size=(6, 39)),
            "actions": rng.uniform(-1, 1, size=(5, 4)),
            "rewards": rng.uniform(0, 10, size=5),
            "successes": np.arange(5) >= 2 + e,
        }
        for e in range(3)
    ]
    demos = Demos.from_episodes(episodes)
    assert demos.successes.dtype == bool and demos.successes.shape == (15,)
    np.testing.assert_array_equal(demos.successes[5:10], episodes[1]["successes"])
    demos.save(tmp_path / "d.npz")
    loaded = Demos.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(loaded.successes, demos.successes)
    train, val = loaded.split(1)
    np.testing.assert_array_equal(train.successes, demos.successes[:10])
    np.testing.assert_array_equal(val.successes, demos.successes[10:])
    # Interleaved rows are regrouped per episode together with their success flags.
    order = np.array([0, 5, 1, 6, 2, 7, 3, 8, 4, 9])
    mixed = Demos.from_arrays(
        demos.observations[order],
        demos.actions[order],
        demos.next_observations[order],
        demos.episode_index[order],
        successes=demos.successes[order],
    )
    np.testing.assert_array_equal(mixed.successes, demos.successes[:10])
    assert (
        Demos.from_arrays(demos.observations, demos.actions, demos.next_observations).successes
        is None
    )


def test_module_imports_without_metaworld():
    code = (
        "import sys; sys.modules['metaworld'] = None\n"
        "from sb3_decil.envs import metaworld as mw\n"
        "try:\n"
        "    mw.make_metaworld_env('drawer-close-v3', 0)\n"
        "except ImportError as error:\n"
        "    assert 'pip install -e \".[metaworld]\"' in str(error), error\n"
        "    assert 'pip install \"metaworld==3.1.1\"' in str(error), error\n"
        "else:\n"
        "    raise SystemExit('no ImportError')\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_noise_levels_share_envs_without_leaking_state():
    """evaluate_under_noise reuses the MetaWorld envs across levels: a level evaluated after
    another gives exactly what it gives alone."""
    from sb3_decil.evaluation import evaluate_under_noise

    expert = mw.metaworld_expert("drawer-close-v3")

    class Predictor:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return expert(obs), state

    def make_env(seed):
        return mw.make_metaworld_env("drawer-close-v3", seed=seed, max_episode_steps=150)

    kwargs = {"n_episodes": 2, "n_envs": 2, "seed": 11}
    together = evaluate_under_noise(Predictor(), make_env, [0.05, 0.0], **kwargs)
    alone = evaluate_under_noise(Predictor(), make_env, [0.0], **kwargs)
    assert together[1].mean_return == alone[0].mean_return
    assert together[0].mean_return != alone[0].mean_return
