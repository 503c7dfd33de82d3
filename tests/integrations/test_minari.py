"""Demos.from_minari on small datasets made here with Minari's own API (no network).

The datasets are written with ``minari.create_dataset_from_buffers`` from expert rollouts
(Minari's ``DataCollector`` would need jax, its ``[create]`` extra). Needs the ``[minari]``
extra (installed in the main venv); where minari is absent, the missing-package error is
checked instead.
"""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest

from sb3_decil import Demos, DemosError, IntersectionExpert
from sb3_decil.data import rollout_episode
from sb3_decil.envs import INTERSECTION_ID

HAS_MINARI = importlib.util.find_spec("minari") is not None
DATASET_ID = "sb3_decil/intersection/expert-v0"


@pytest.fixture
def local_datasets(tmp_path, monkeypatch):
    """Minari's dataset root for this test (instead of ~/.minari/datasets)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def make_dataset(dataset_id: str, n_episodes: int, success_from: int | None = None):
    """A local Minari dataset of ``n_episodes`` expert episodes (reset seeds 0..n-1) and the
    same episodes as dicts; with ``success_from`` the infos carry ``success`` = t >= it."""
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make(INTERSECTION_ID)
    expert = IntersectionExpert(seed=0)
    episodes, buffers = [], []
    for seed in range(n_episodes):
        episode = rollout_episode(env, expert, seed=seed)  # Intersection reports no success
        n = len(episode["actions"])
        infos = None if success_from is None else {"success": np.arange(n + 1) >= success_from}
        buffers.append(
            EpisodeBuffer(
                id=seed,
                seed=seed,
                observations=list(episode["observations"]),
                actions=list(episode["actions"]),
                rewards=list(episode["rewards"]),
                terminations=[False] * n,
                truncations=[False] * (n - 1) + [True],
                infos=infos,
            )
        )
        episodes.append(episode)
    with pytest.warns(UserWarning):  # Minari asks for an eval_env and reference scores
        dataset = minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, algorithm_name="IntersectionExpert"
        )
    return dataset, episodes


@pytest.mark.skipif(not HAS_MINARI, reason="needs the [minari] extra")
def test_from_minari_reads_a_local_dataset(local_datasets):
    dataset, episodes = make_dataset(DATASET_ID, 3)
    assert (local_datasets / "sb3_decil").is_dir()  # written where the test asked
    reference = Demos.from_episodes(episodes)
    for demos in (Demos.from_minari(dataset), Demos.from_minari(DATASET_ID)):
        assert demos.n_episodes == 3 and len(demos) == 60
        for name in ("observations", "actions", "next_observations", "episode_index", "rewards"):
            np.testing.assert_array_equal(getattr(demos, name), getattr(reference, name))
        assert demos.successes is None


@pytest.mark.skipif(not HAS_MINARI, reason="needs the [minari] extra")
def test_from_minari_keeps_success_flags(local_datasets):
    dataset, _ = make_dataset("sb3_decil/success-v0", 2, success_from=10)
    demos = Demos.from_minari(dataset)
    after_each_step = np.arange(1, 21) >= 10
    np.testing.assert_array_equal(demos.successes, np.concatenate([after_each_step] * 2))


@pytest.mark.skipif(not HAS_MINARI, reason="needs the [minari] extra")
def test_from_minari_refuses_what_is_not_a_dataset(local_datasets):
    with pytest.raises(TypeError, match="minari.MinariDataset or a dataset id"):
        Demos.from_minari(42)
    with pytest.raises(Exception, match="sb3_decil/absent"):
        Demos.from_minari("sb3_decil/absent-v0")  # not on this machine: never downloaded


@pytest.mark.skipif(not HAS_MINARI, reason="needs the [minari] extra")
def test_a_dataset_with_discrete_actions_is_refused(local_datasets):
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make("CartPole-v1")
    observation, _ = env.reset(seed=0)
    observations, actions, rewards = [observation], [], []
    for _ in range(5):
        actions.append(1)
        observation, reward, *_ = env.step(1)
        observations.append(observation)
        rewards.append(reward)
    buffer = EpisodeBuffer(
        id=0, seed=0, observations=observations, actions=actions, rewards=rewards,
        terminations=[False] * 5, truncations=[False] * 4 + [True],
    )  # fmt: skip
    with pytest.warns(UserWarning):
        dataset = minari.create_dataset_from_buffers(
            "sb3_decil/cartpole-v0", [buffer], env=env, algorithm_name="constant"
        )
    with pytest.raises(DemosError, match=r"action space Discrete\(2\); sb3_decil needs flat"):
        Demos.from_minari(dataset)


@pytest.mark.skipif(HAS_MINARI, reason="minari is installed")
def test_without_minari_the_error_says_how_to_install():
    with pytest.raises(ImportError, match=r"pip install -e \"\.\[minari\]\""):
        Demos.from_minari("anything")
