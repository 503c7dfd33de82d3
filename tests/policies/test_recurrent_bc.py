"""Method tests of RecurrentBC: its windows, its noise, its memory and its recurrent predict."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_decil import BC, Demos, HyperparameterError, RecurrentBC, load_policy
from sb3_decil.data.batch import window_rows
from sb3_decil.policies.recurrent_bc import WindowBatch
from sb3_decil.smoothing import stack_frames
from tests.helpers import TINY, box_space

CLEAN = {"noise_std": 0.0, "noise_std_max": None, "clean_fraction": 0.0}
"""No noise augmentation: the memory tests isolate what the history buys."""


def _previous_observation_demos(n_episodes: int, seed: int, steps: int = 30) -> Demos:
    """Episodes of i.i.d. observations o_t ~ U(-1, 1)^2 whose expert action is the previous
    observation, a_t = o_{t-1} (a_0 = o_0): o_t says nothing about a_t."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        observations = rng.uniform(-1, 1, size=(steps + 1, 2)).astype(np.float32)
        actions = np.concatenate([observations[:1], observations[:-2]])
        episodes.append({"observations": observations, "actions": actions})
    return Demos.from_episodes(episodes)


def _episode_actions(policy, observations: np.ndarray) -> np.ndarray:
    """Actions along one episode of (T, dim) observations through predict's state."""
    actions, state = [], None
    for t, obs in enumerate(observations):
        action, state = policy.predict(obs, state=state, episode_start=np.array([t == 0]))
        actions.append(action)
    return np.asarray(actions)


@pytest.fixture(scope="module")
def memory_task():
    """RecurrentBC (window 3), its memory-less control (window 1) and BC, trained on the same
    previous-observation demos, and held-out episodes."""
    demos = _previous_observation_demos(40, seed=0)
    network = {"hidden_dim": 32, "n_layers": 2, "seed": 0}
    policies = {
        "recurrent": RecurrentBC(box_space(2), box_space(2), window=3, recurrent_dim=32,
                                 **CLEAN, **network),
        "memory-less": RecurrentBC(box_space(2), box_space(2), window=1, recurrent_dim=32,
                                   **CLEAN, **network),
        "BC": BC(box_space(2), box_space(2), **network),
    }  # fmt: skip
    for policy in policies.values():
        policy.learn_from_demos(demos, n_epochs=300, batch_size=256)
    return policies, _previous_observation_demos(10, seed=1)


def test_windows_are_the_episode_frame_stacks():
    demos = _previous_observation_demos(3, seed=0, steps=5)
    policy = RecurrentBC(box_space(2), box_space(2), window=4, **TINY)
    policy.obs_normalizer.fit(demos.states())
    policy.action_normalizer.fit(demos.actions)
    batch = policy.to_batch(demos)
    assert isinstance(batch, WindowBatch) and len(batch) == len(demos) == 15
    stacks = stack_frames(demos, 4).observations.reshape(15, 4, 2)
    torch.testing.assert_close(batch.obs, policy.obs_normalizer(torch.as_tensor(stacks)))
    assert batch.pad.tolist() == [3, 2, 1, 0, 0] * 3
    assert len(batch[2:7]) == 5 and torch.equal(batch[torch.tensor([4])].pad, batch.pad[4:5])
    rows, pad = window_rows(np.array([5, 5, 2, 2, 2]), 2)
    assert rows.tolist() == [[0, 0], [0, 1], [2, 2], [2, 3], [3, 4]]
    assert pad.tolist() == [1, 0, 1, 0, 0]


def test_each_window_gets_one_noise_level_and_its_copies_one_reading():
    policy = RecurrentBC(box_space(500), box_space(1), window=4, clean_fraction=0.3, **TINY)
    n = 2000
    pad = torch.arange(n) % 4  # 3, 2, 1 or no copies of the first reading
    batch = WindowBatch(torch.zeros(n, 4, 500), torch.zeros(n, 1), pad)
    noisy = policy.noisy_windows(batch, torch.Generator().manual_seed(0))
    for row in (0, 1, 2, 5):  # the copies carry the first reading's noise, the rest their own
        first = int(pad[row])
        for position in range(first):
            assert torch.equal(noisy[row, position], noisy[row, first])
        assert not torch.equal(noisy[row, first], noisy[row, 3]) or (noisy[row] == 0).all()
    spread = noisy[:, -1].std(dim=1)  # one std per window, shared by its readings
    torch.testing.assert_close(noisy[:, -2].std(dim=1)[pad < 3], spread[pad < 3], rtol=0.2,
                               atol=1e-6)  # fmt: skip
    clean = spread == 0
    assert abs(clean.float().mean().item() - 0.3) < 0.05
    assert spread[~clean].min() > 0.1 * 0.85 and spread[~clean].max() < 4.0 * 1.15
    again = policy.noisy_windows(batch, torch.Generator().manual_seed(0))
    assert torch.equal(noisy, again)  # the generator is the only source


def test_the_history_is_what_predicts_the_previous_observation(memory_task):
    policies, held_out = memory_task
    errors = {}
    for name, policy in policies.items():
        squared = []
        for episode in range(held_out.n_episodes):
            rows = held_out.episode_index == episode
            actions = _episode_actions(policy, held_out.observations[rows])
            squared.append((actions - held_out.actions[rows]) ** 2)
        errors[name] = float(np.mean(np.concatenate(squared)))
    # an action of 0 errs by E[o^2] = 1/3 per dim; the memory-less fits can do no better
    assert errors["BC"] > 0.25 and errors["memory-less"] > 0.25, errors
    assert errors["recurrent"] < 0.1 * min(errors["BC"], errors["memory-less"]), errors


def test_episode_start_restarts_the_history(memory_task):
    policy = memory_task[0]["recurrent"]
    held_out = memory_task[1]
    first = held_out.observations[held_out.episode_index == 0]
    second = held_out.observations[held_out.episode_index == 1]
    alone = _episode_actions(policy, second)
    old = None
    for obs in first[:5]:  # some history of another episode
        _, old = policy.predict(obs, state=old)
    carried, _ = policy.predict(second[0], state=old, episode_start=np.array([False]))
    assert not np.allclose(carried, alone[0])  # without the flag the old history counts
    action, state = policy.predict(second[0], state=old, episode_start=np.array([True]))
    np.testing.assert_array_equal(action, alone[0])
    for t in range(1, 6):
        action, state = policy.predict(second[t], state=state, episode_start=np.array([False]))
        np.testing.assert_array_equal(action, alone[t])
    np.testing.assert_array_equal(state[0][0], second[4:6])  # the last window - 1 readings


def test_batched_predict_equals_each_env_alone(memory_task):
    policy = memory_task[0]["recurrent"]
    rng = np.random.default_rng(3)
    n_envs, steps = 4, 12
    observations = rng.uniform(-1, 1, size=(steps, n_envs, 2)).astype(np.float32)
    starts = rng.random((steps, n_envs)) < 0.2
    starts[0] = True
    batched, state = [], None
    for t in range(steps):
        actions, state = policy.predict(observations[t], state=state, episode_start=starts[t])
        batched.append(actions)
    for env in range(n_envs):
        alone, state = [], None
        for t in range(steps):
            action, state = policy.predict(
                observations[t, env], state=state, episode_start=np.array([starts[t, env]])
            )
            alone.append(action)
        np.testing.assert_allclose(np.asarray(batched)[:, env], alone, rtol=1e-5, atol=1e-6)


def test_save_and_load_give_the_same_actions_along_an_episode(memory_task, tmp_path):
    policy = memory_task[0]["recurrent"]
    policy.save(tmp_path / "recurrent.safetensors")
    loaded = load_policy(tmp_path / "recurrent.safetensors")
    assert type(loaded) is RecurrentBC and loaded.hyperparameters == policy.hyperparameters
    episode = memory_task[1].observations[:20]
    np.testing.assert_array_equal(
        _episode_actions(loaded, episode), _episode_actions(policy, episode)
    )


def test_windows_with_more_leading_dims_act_as_their_rows_alone():
    policy = RecurrentBC(box_space(3), box_space(2), window=4, seed=0, **TINY)
    windows = torch.randn(2, 5, 4, 3, generator=torch.Generator().manual_seed(0))
    stacked = policy.act_on_windows(windows)
    assert stacked.shape == (2, 5, 2)
    for k in range(2):
        torch.testing.assert_close(stacked[k], policy.act_on_windows(windows[k]))


def test_default_noise_augmentation_and_window():
    policy = RecurrentBC(box_space(3), box_space(1), **TINY)
    assert (policy.noise_std, policy.noise_std_max, policy.clean_fraction) == (0.1, 4.0, 0.2)
    assert (policy.window, policy.recurrent_dim) == (10, 128)


@pytest.mark.parametrize(
    ("settings", "named"),
    [
        ({"window": 0}, "window"),
        ({"window": 2.5}, "window"),
        ({"recurrent_dim": 0}, "recurrent_dim"),
        ({"noise_std": 5.0}, "noise_std_max"),  # above the default range's top
        ({"clean_fraction": 2.0}, "clean_fraction"),
    ],
)
def test_bad_settings_are_named(settings, named):
    with pytest.raises(HyperparameterError, match=named):
        RecurrentBC(box_space(3), box_space(1), **settings)


def test_a_state_of_the_wrong_shape_is_refused(memory_task):
    policy = memory_task[0]["recurrent"]
    with pytest.raises(ValueError, match=r"state array 0 must have shape \(1, 2, 2\)"):
        policy.predict(np.zeros(2, np.float32), state=(np.zeros((1, 3, 2)),))
    with pytest.raises(ValueError, match="1-tuple returned by predict"):
        policy.predict(np.zeros(2, np.float32), state=np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="episode_start must have shape"):
        policy.predict(np.zeros((2, 2), np.float32), state=None, episode_start=np.ones(3, bool))
