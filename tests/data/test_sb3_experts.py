"""SB3 models as experts: an algorithm (its deterministic ``predict``; its ``seed`` is an int,
not a method), its ``.policy``, our policies and plain callables, in Box and Discrete envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC

from sb3_decil import BC, Demos, collect_demos
from sb3_decil.envs import CARTPOLE_ID, INTERSECTION_ID
from tests.helpers import TINY


@pytest.fixture(scope="module")
def ppo():
    """PPO on CartPole for 512 steps (two rollouts of 256; ~2 s), with an int seed."""
    torch.set_num_threads(1)
    model = PPO("MlpPolicy", CARTPOLE_ID, n_steps=256, batch_size=64, n_epochs=2, seed=0)
    return model.learn(512)


@pytest.fixture(scope="module")
def sac():
    """SAC on Intersection for 300 steps (learning from step 100; ~3 s), with an int seed."""
    model = SAC("MlpPolicy", INTERSECTION_ID, learning_starts=100, seed=0)
    return model.learn(300)


def test_an_sb3_algorithm_is_an_expert_in_a_discrete_env(ppo):
    assert ppo.seed == 0  # an int: what Demos.collect used to call
    env = gym.make(CARTPOLE_ID)
    demos = Demos.collect(env, ppo, n_episodes=3, seed=0)
    assert demos.discrete_actions and demos.n_episodes == 3
    expected, _ = ppo.predict(demos.observations, deterministic=True)
    np.testing.assert_array_equal(demos.actions, expected)
    from_policy = Demos.collect(env, ppo.policy, n_episodes=3, seed=0)  # its SB3 policy
    np.testing.assert_array_equal(from_policy.actions, demos.actions)
    again = collect_demos(lambda seed: gym.make(CARTPOLE_ID), ppo, 2, seed=0)
    assert again.discrete_actions and again.n_episodes == 2


def test_an_sb3_algorithm_is_an_expert_in_a_box_env_and_a_clone_learns_from_it(sac):
    env = gym.make(INTERSECTION_ID)
    demos = Demos.collect(env, sac, n_episodes=2, seed=0)
    assert demos.actions.shape == (40, 2) and demos.actions.dtype == np.float32
    expected, _ = sac.predict(demos.observations, deterministic=True)
    np.testing.assert_allclose(demos.actions, expected, atol=1e-6)  # batched vs one by one
    cached = collect_demos(lambda seed: gym.make(INTERSECTION_ID), sac.policy, 2, seed=0)
    assert len(cached) == 40
    clone = BC(env.observation_space, env.action_space, seed=0, **TINY)
    clone.learn_from_demos(demos, gradient_steps=3)
    assert Demos.collect(env, clone, n_episodes=1, seed=0).actions.shape == (20, 2)


def test_a_callable_and_an_object_without_predict():
    env = gym.make(CARTPOLE_ID)
    demos = Demos.collect(env, lambda obs: int(obs[2] > 0), n_episodes=1, seed=0)
    assert demos.discrete_actions
    with pytest.raises(TypeError, match="callable obs -> action or have an SB3-style predict"):
        Demos.collect(env, object(), n_episodes=1, seed=0)
