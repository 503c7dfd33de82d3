"""collect_demos: fresh env per episode, success filter, cache, any expert kind."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_decil import BC, DemoCollectionError, Demos, DemosError, IntersectionExpert, collect_demos
from sb3_decil.data.collect import derived_seed
from sb3_decil.data.rollout import action_function
from sb3_decil.envs import INTERSECTION_ID
from tests.helpers import TINY


def make_env(seed: int) -> gym.Env:
    return gym.make(INTERSECTION_ID)


class SucceedsOnOddSeeds(gym.Wrapper):
    """Intersection whose episodes 'succeed' when reset with an odd seed."""

    def reset(self, *, seed=None, options=None):
        self._success = seed is not None and seed % 2 == 1
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "success": self._success}


def test_same_arguments_same_demos_and_seeds_differ_per_attempt():
    first = collect_demos(make_env, IntersectionExpert(), 3, seed=5)
    again = collect_demos(make_env, IntersectionExpert(), 3, seed=5)
    other = collect_demos(make_env, IntersectionExpert(), 3, seed=6)
    np.testing.assert_array_equal(first.observations, again.observations)
    assert not np.array_equal(first.observations, other.observations)
    assert first.n_episodes == 3
    assert len({derived_seed(5, k) for k in range(100)} | {derived_seed(6, 0)}) == 101


def test_success_filter_keeps_only_successful_episodes_and_gives_up_with_a_named_error():
    def make(seed):
        return SucceedsOnOddSeeds(gym.make(INTERSECTION_ID))

    demos = collect_demos(make, IntersectionExpert(), 2, seed=0, only_successful=True)
    assert demos.successes.all() and demos.n_episodes == 2
    odd_seeds = [s for s in (derived_seed(0, k) for k in range(50)) if s % 2 == 1]
    for episode, env_seed in enumerate(odd_seeds[:2]):
        start, _ = gym.make(INTERSECTION_ID).reset(seed=env_seed)
        np.testing.assert_array_equal(demos.observations[demos.episode_index == episode][0], start)
    with pytest.raises(DemoCollectionError, match="succeeded in only 0 of 2 .*never put"):
        collect_demos(
            make_env, IntersectionExpert(), 1, seed=0, only_successful=True, max_attempts=2
        )
    with pytest.raises(DemoCollectionError, match=r"succeeded in only 1 of 3 episodes \(seed 0\);"):
        collect_demos(make, IntersectionExpert(), 2, seed=0, only_successful=True, max_attempts=3)


class SucceedsOnlyOnOddSeedsSays(SucceedsOnOddSeeds):
    """As SucceedsOnOddSeeds, but "success" is in the info only on a successful episode."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return (
            obs,
            reward,
            terminated,
            truncated,
            {k: v for k, v in info.items() if k != "success" or v},
        )


@pytest.mark.parametrize("collect", ["collect_demos", "Demos.collect"])
def test_collected_demos_keep_the_envs_success_flags_and_none_when_it_reports_none(collect):
    def gather(wrapper, n=4):
        if collect == "collect_demos":
            return collect_demos(
                lambda s: wrapper(gym.make(INTERSECTION_ID)), IntersectionExpert(), n, 0
            )
        return Demos.collect(wrapper(gym.make(INTERSECTION_ID)), IntersectionExpert(), n, seed=0)

    for wrapper in (SucceedsOnOddSeeds, SucceedsOnlyOnOddSeedsSays):
        demos = gather(wrapper)
        per_episode = [demos.successes[demos.episode_index == e] for e in range(demos.n_episodes)]
        assert {bool(flags.all()) for flags in per_episode} == {True, False}
        assert all(flags.all() or not flags.any() for flags in per_episode)
    assert gather(lambda env: env).successes is None


@pytest.mark.parametrize("max_attempts", [1, 2.5, "3"])
def test_max_attempts_below_n_episodes_or_not_an_int_is_refused_before_any_episode(max_attempts):
    with pytest.raises(DemosError, match=r"max_attempts must be an int >= n_episodes \(2\)"):
        collect_demos(
            lambda seed: pytest.fail("no episode should run"),
            IntersectionExpert(),
            2,
            0,
            max_attempts=max_attempts,
        )


def test_cache_is_written_then_read(tmp_path):
    path = tmp_path / "sub" / "demos.npz"
    written = collect_demos(make_env, IntersectionExpert(), 2, seed=1, cache_path=path)
    assert path.is_file()
    read = collect_demos(
        lambda seed: pytest.fail("the cache should have been used"),
        IntersectionExpert(),
        2,
        1,
        cache_path=path,
    )
    np.testing.assert_array_equal(written.actions, read.actions)


def test_an_sb3_policy_is_used_through_predict_not_its_torch_call(intersection_env):
    demos = Demos.collect(intersection_env, IntersectionExpert(), n_episodes=2, seed=0)
    policy = BC(intersection_env.observation_space, intersection_env.action_space, seed=0, **TINY)
    policy.learn_from_demos(demos, n_epochs=2)
    act = action_function(policy)
    obs = demos.observations[0]
    np.testing.assert_array_equal(act(obs), policy.predict(obs, deterministic=True)[0])
    rolled = collect_demos(make_env, policy, 1, seed=0)
    assert rolled.n_episodes == 1


def test_bad_arguments():
    with pytest.raises(DemosError, match="n_episodes must be an int >= 1, got 0"):
        collect_demos(make_env, IntersectionExpert(), 0, seed=0)
    with pytest.raises(DemosError, match="n_episodes must be an int >= 1, got 1.5"):
        collect_demos(make_env, IntersectionExpert(), 1.5, seed=0)
    with pytest.raises(DemosError, match="seed must be an int >= 0, got None"):
        collect_demos(make_env, IntersectionExpert(), 1, seed=None)
    with pytest.raises(TypeError, match="expert must be a callable"):
        action_function(object())
