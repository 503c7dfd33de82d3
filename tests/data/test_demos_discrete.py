"""Demos of a Discrete action space: (N,) int64 actions through every constructor, check,
split, file and collection."""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env

from sb3_decil import DemoCollectionError, Demos, SpaceMismatchError, collect_demos, make_expert
from sb3_decil.envs import CARTPOLE_ID

OBS_SPACE = spaces.Box(-np.inf, np.inf, (4,), np.float32)


@pytest.fixture(scope="module")
def demos():
    return Demos.collect(gym.make(CARTPOLE_ID), make_expert(CARTPOLE_ID), n_episodes=3, seed=0)


def test_collecting_in_cartpole_keeps_integer_actions(demos):
    assert demos.discrete_actions and demos.actions.shape == (1500,)
    assert demos.actions.dtype == np.int64 and set(np.unique(demos.actions)) == {0, 1}
    assert demos.act_dim == 1 and "discrete actions" in repr(demos)
    env = gym.make(CARTPOLE_ID)
    demos.check_spaces(env.observation_space, env.action_space)
    again = Demos.collect(CARTPOLE_ID, make_expert(CARTPOLE_ID), n_episodes=3, seed=0)
    np.testing.assert_array_equal(again.actions, demos.actions)


def test_collect_demos_takes_a_discrete_env(demos):
    collected = collect_demos(lambda seed: gym.make(CARTPOLE_ID), make_expert(CARTPOLE_ID), 2, 0)
    assert collected.discrete_actions and collected.n_episodes == 2


def test_discrete_demos_survive_files_splits_and_selections(demos, tmp_path):
    demos.save(tmp_path / "cartpole.npz")
    loaded = Demos.load(tmp_path / "cartpole.npz")
    assert loaded.actions.dtype == np.int64
    np.testing.assert_array_equal(loaded.actions, demos.actions)
    train, val = loaded.split(val_episodes=1)
    assert train.discrete_actions and val.discrete_actions and len(train) + len(val) == 1500
    picked = loaded.select_episodes([2, 2])
    np.testing.assert_array_equal(picked.actions[:500], picked.actions[500:])


def test_integer_vectors_are_discrete_and_everything_else_continuous():
    obs = np.zeros((4, 4), np.float32)
    assert Demos.from_arrays(obs, np.array([0, 1, 1, 0]), obs).discrete_actions
    assert Demos.from_arrays(obs, np.array([0, 1, 1, 0], np.uint8), obs).actions.dtype == np.int64
    for continuous in (np.zeros(4), np.zeros((4, 1), np.int64), np.zeros((4, 2))):
        demos = Demos.from_arrays(obs, continuous, obs)
        assert not demos.discrete_actions and demos.actions.dtype == np.float32
    episodes = [{"observations": np.zeros((3, 4)), "actions": np.array([1, 0])}] * 2
    assert Demos.from_episodes(episodes).actions.tolist() == [1, 0, 1, 0]


def test_imitations_discrete_transitions_are_read_as_discrete():
    # the fields imitation's Transitions carry for a Discrete env (acts (N,) int64)
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    transitions = SimpleNamespace(
        obs=obs[:-1],
        acts=np.array([0, 1, 1, 0, 1]),
        next_obs=obs[1:],
        dones=np.array([0, 0, 0, 0, 1], bool),
        infos=[{"executed_action": [float(a)]} for a in (0, 1, 0, 0, 1)],
    )
    demos = Demos.from_imitation(transitions)
    assert demos.discrete_actions and demos.actions.tolist() == [0, 1, 1, 0, 1]
    assert demos.action_executed.tolist() == [True, True, False, True, True]


def test_the_spaces_check_names_the_kind_of_action(demos):
    continuous = Demos.from_arrays(np.zeros((3, 4)), np.zeros((3, 1)), np.zeros((3, 4)))
    with pytest.raises(SpaceMismatchError, match="continuous actions of shape \\(3, 1\\).*int64"):
        continuous.check_spaces(OBS_SPACE, spaces.Discrete(2))
    with pytest.raises(SpaceMismatchError, match="discrete actions.*astype\\(np.float32\\)"):
        demos.check_spaces(OBS_SPACE, spaces.Box(-1, 1, (1,), np.float32))
    with pytest.raises(SpaceMismatchError, match="action [01] \\(row 0\\), outside.*actions 2..3"):
        demos.check_spaces(OBS_SPACE, spaces.Discrete(2, start=2))


def test_an_expert_without_a_valid_discrete_action_is_named():
    env = gym.make(CARTPOLE_ID)
    for bad in (0.5, np.array([0, 1]), 2, "left"):
        with pytest.raises(DemoCollectionError, match="for the action space Discrete\\(2\\)"):
            Demos.collect(env, lambda obs, bad=bad: bad, n_episodes=1, seed=0)
    ok = Demos.collect(env, lambda obs: np.array([1.0]), n_episodes=1, seed=0)  # integral
    assert ok.actions.dtype == np.int64


def test_a_vec_env_gets_told_what_to_pass():
    venv = make_vec_env(CARTPOLE_ID, n_envs=2)
    with pytest.raises(TypeError, match="needs one Gymnasium env, got a DummyVecEnv.*gym.make"):
        Demos.collect(venv, make_expert(CARTPOLE_ID), n_episodes=1, seed=0)
    with pytest.raises(TypeError, match="needs one Gymnasium env, got a DummyVecEnv"):
        collect_demos(lambda seed: venv, make_expert(CARTPOLE_ID), 1, 0)
