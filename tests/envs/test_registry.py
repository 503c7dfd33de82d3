"""Every registered env id comes with its expert; experts are SB3-style policies too."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_decil import IntersectionExpert, make_expert
from sb3_decil.envs import (
    CARTPOLE_ID,
    ENVS,
    INTERSECTION_ID,
    CartPoleExpert,
    EnvEntry,
    canonical_env_id,
    metaworld_env_id,
    register_env,
)
from sb3_decil.envs.metaworld import MT50_TASKS
from sb3_decil.errors import MethodOutputError
from sb3_decil.evaluation import evaluate_under_noise


def test_every_mt50_task_and_intersection_are_registered_with_an_expert():
    assert INTERSECTION_ID in ENVS and isinstance(make_expert(INTERSECTION_ID), IntersectionExpert)
    assert len(MT50_TASKS) == 50
    for task in MT50_TASKS:
        assert metaworld_env_id(task) in gym.registry and metaworld_env_id(task) in ENVS
        assert ENVS[metaworld_env_id(task)].successful_demos_only
    with pytest.raises(ValueError, match="no scripted expert for env 'MountainCar-v0'"):
        make_expert("MountainCar-v0")


def test_the_cartpole_expert_is_a_discrete_sb3_policy_that_balances_500_steps():
    expert = make_expert(CARTPOLE_ID)
    env = gym.make(CARTPOLE_ID)
    assert isinstance(expert, CartPoleExpert)
    assert (expert.observation_space, expert.action_space) == (
        env.observation_space,
        env.action_space,
    )
    obs, _ = env.reset(seed=0)
    action, state = expert.predict(obs)
    assert action.shape == () and action.dtype == np.int64 and state is None
    assert env.action_space.contains(action.item())
    actions, _ = expert.predict(np.stack([obs, -obs]))
    assert actions.shape == (2,) and actions.dtype == np.int64 and actions[0] != actions[1]
    venv = make_vec_env(CARTPOLE_ID, n_envs=4, seed=100)
    returns, _ = evaluate_policy(expert, venv, n_eval_episodes=20, return_episode_rewards=True)
    assert min(returns) == 500  # CartPole-v1's cap, on every episode


def test_static_task_list_matches_the_installed_metaworld():
    pytest.importorskip("metaworld")
    from sb3_decil.envs.metaworld import metaworld_task_names

    assert sorted(MT50_TASKS) == sorted(metaworld_task_names())


def test_intersection_expert_is_an_sb3_policy():
    expert = IntersectionExpert(seed=0)
    env = gym.make(INTERSECTION_ID)
    assert expert.observation_space == env.observation_space
    assert expert.action_space == env.action_space
    obs, _ = env.reset(seed=0)
    action, state = expert.predict(obs)
    assert action.shape == (2,) and action.dtype == np.float32 and state is None
    assert expert.predict(np.stack([obs, obs]))[0].shape == (2, 2)
    with pytest.raises(ValueError, match=r"shape \(4,\) or \(B, 4\)"):
        expert(np.zeros(3))
    venv = make_vec_env(INTERSECTION_ID, n_envs=2, seed=0)
    mean_return, _ = evaluate_policy(expert, venv, n_eval_episodes=4)
    assert mean_return > 10  # the expert scores ~15, a do-nothing policy 0
    rows = evaluate_under_noise(
        expert,
        lambda seed: gym.make(INTERSECTION_ID),
        [0.0],
        n_episodes=4,
        obs_mode="gaussian",
        act_mode="gaussian",
        obs_std=np.ones(4),
        act_std=np.ones(2),
    )
    assert rows[0].n_episodes == 4


@pytest.mark.metaworld
def test_metaworld_id_makes_the_task_and_its_expert_has_the_env_spaces():
    pytest.importorskip("metaworld")
    env_id = metaworld_env_id("drawer-close-v3")
    env = gym.make(env_id, seed=3)
    expert = make_expert(env_id)
    assert expert.observation_space == env.observation_space and env.observation_space.shape == (
        39,
    )
    obs, _ = env.reset()
    action, _ = expert.predict(obs)
    assert action.shape == (4,) and np.all(np.abs(action) <= 1)
    env.close()


def _extra_missing(env_id: str) -> str | None:
    """The extra ``env_id`` needs when it is not installed, else None."""
    import importlib.util

    for prefix, module in (
        (metaworld_env_id(""), "metaworld"),
        ("sb3_decil/Highway", "highway_env"),
    ):
        if env_id.startswith(prefix) and importlib.util.find_spec(module) is None:
            return module
    return None


# every id with an expert, but one MetaWorld task for all 50 (same entry point, ~1 s each)
VEC_ENV_IDS = [
    env_id
    for env_id in sorted(ENVS)
    if not env_id.startswith(metaworld_env_id("")) or env_id == metaworld_env_id("drawer-close-v3")
]


@pytest.mark.parametrize("env_id", VEC_ENV_IDS)
def test_sb3s_make_vec_env_makes_every_registered_id(env_id):
    # SB3 asks for render_mode="rgb_array" and falls back only on a TypeError
    if (missing := _extra_missing(env_id)) is not None:
        pytest.skip(f"needs {missing}")
    venv = make_vec_env(env_id, n_envs=2, seed=0)
    try:
        assert venv.render_mode == "rgb_array"
        obs = venv.reset()
        assert obs.shape == (2, *venv.observation_space.shape)
        venv.step(np.array([venv.action_space.sample() for _ in range(2)]))
        if not env_id.startswith(metaworld_env_id("")):  # MuJoCo needs an off-screen GL here
            frame = venv.env_method("render", indices=0)[0]
            assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
        unrendered = gym.make(env_id, render_mode=None)  # None, as gymnasium passes it
        assert unrendered.render_mode is None
        unrendered.close()
    finally:
        venv.close()


@pytest.mark.metaworld
def test_the_clis_metaworld_spelling_is_a_gymnasium_id_too():
    pytest.importorskip("metaworld")
    alias = "metaworld/drawer-close-v3"
    assert canonical_env_id(alias) == metaworld_env_id("drawer-close-v3")
    assert canonical_env_id(INTERSECTION_ID) == INTERSECTION_ID
    env = gym.make(alias, seed=3)
    same = gym.make(metaworld_env_id("drawer-close-v3"), seed=3)
    np.testing.assert_array_equal(env.reset()[0], same.reset()[0])
    assert isinstance(make_expert(alias), type(make_expert(metaworld_env_id("drawer-close-v3"))))
    env.close()
    same.close()


def test_an_id_taken_by_another_entry_point_is_refused_and_a_rerun_updates_its_entry():
    intersection = ENVS[INTERSECTION_ID]
    with pytest.raises(ValueError, match="already registered, with entry point"):
        register_env(INTERSECTION_ID, "my_envs:Other", EnvEntry(make_expert=CartPoleExpert))
    assert ENVS[INTERSECTION_ID] is intersection  # nothing half-replaced
    assert isinstance(make_expert(INTERSECTION_ID), IntersectionExpert)
    env_id = "tests_registry/Intersection-again-v0"
    entry_point = "sb3_decil.envs.intersection:IntersectionEnv"
    try:
        register_env(env_id, entry_point, EnvEntry(make_expert=IntersectionExpert))
        rerun = EnvEntry(make_expert=IntersectionExpert, successful_demos_only=True)
        register_env(env_id, entry_point, rerun)  # a re-run cell: same entry point
        assert ENVS[env_id] is rerun
    finally:
        ENVS.pop(env_id, None)
        gym.registry.pop(env_id, None)


def test_a_scripted_expert_must_return_one_action_per_observation():
    class FlatExpert(IntersectionExpert):
        def act(self, observations):
            return super().act(observations)[0]  # one action for the whole batch

    expert, obs = FlatExpert(), np.zeros((3, 4))
    with pytest.raises(MethodOutputError, match=r"FlatExpert.act must return .* \(3, 2\)"):
        expert(obs)
    with pytest.raises(MethodOutputError, match=r"\(1, 2\) for 1 observations, got \(2,\)"):
        expert(obs[0])
    assert IntersectionExpert()(obs).shape == (3, 2)
