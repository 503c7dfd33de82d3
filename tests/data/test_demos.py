"""Tests of sb3_decil.demos.Demos: construction, validation, splitting, persistence, collection."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces

import sb3_decil  # noqa: F401  (registers sb3_decil/Intersection-v0)
from sb3_decil import BC, Demos, DemosError, IntersectionExpert, SpaceMismatchError
from tests.helpers import FakeTrajectory, FakeTransitions

OBS_DIM, ACT_DIM = 3, 2


def make_episode(
    episode: int, n_actions: int, n_obs: int | None = None, rewards: bool = True
) -> dict:
    """An episode whose every state is unique and tells its origin: obs[t, 0] = 100 * episode + t."""
    n_obs = n_actions + 1 if n_obs is None else n_obs
    t = np.arange(n_obs, dtype=np.float64)
    obs = np.stack(
        [100.0 * episode + t, np.sin(t + episode), np.full(n_obs, float(episode))], axis=1
    )
    act = np.stack([np.cos(np.arange(n_actions) + episode), 0.5 * np.arange(n_actions)], axis=1)
    result = {"observations": obs, "actions": act}
    if rewards:
        result["rewards"] = -np.arange(n_actions, dtype=np.float64) - 10.0 * episode
    return result


def origin_episodes(demos: Demos) -> set[int]:
    """Original episode ids of demos built from make_episode."""
    return set(np.floor(demos.observations[:, 0] / 100.0).astype(int).tolist())


def assert_no_boundary_crossing(demos: Demos) -> None:
    same = demos.episode_index[1:] == demos.episode_index[:-1]
    # Inside an episode, x_{t+1} of a row is x_t of the next row.
    np.testing.assert_array_equal(demos.next_observations[:-1][same], demos.observations[1:][same])
    # With make_episode data, x_{t+1} is always the next time step of the same episode.
    np.testing.assert_array_equal(demos.next_observations[:, 0], demos.observations[:, 0] + 1.0)
    np.testing.assert_array_equal(demos.next_observations[:, 2], demos.observations[:, 2])


# ---------------------------------------------------------------------- from_episodes
def test_from_episodes_obs_one_longer_than_actions():
    episodes = [make_episode(0, 4), make_episode(1, 6), make_episode(2, 3)]
    demos = Demos.from_episodes(episodes)

    assert len(demos) == 4 + 6 + 3
    assert demos.n_episodes == 3
    assert demos.obs_dim == OBS_DIM and demos.act_dim == ACT_DIM
    np.testing.assert_array_equal(demos.episode_index, [0] * 4 + [1] * 6 + [2] * 3)
    for number, episode in enumerate(episodes):
        rows = demos.episode_index == number
        np.testing.assert_array_equal(
            demos.observations[rows], episode["observations"][:-1].astype(np.float32)
        )
        np.testing.assert_array_equal(
            demos.next_observations[rows], episode["observations"][1:].astype(np.float32)
        )
        np.testing.assert_array_equal(demos.actions[rows], episode["actions"].astype(np.float32))
        np.testing.assert_array_equal(demos.rewards[rows], episode["rewards"].astype(np.float32))
    assert_no_boundary_crossing(demos)


def test_from_episodes_equal_lengths_drops_last_step():
    episodes = [make_episode(0, 5, n_obs=5), make_episode(1, 4, n_obs=4)]
    demos = Demos.from_episodes(episodes)

    assert len(demos) == 4 + 3
    np.testing.assert_array_equal(demos.episode_index, [0] * 4 + [1] * 3)
    for number, episode in enumerate(episodes):
        rows = demos.episode_index == number
        np.testing.assert_array_equal(
            demos.observations[rows], episode["observations"][:-1].astype(np.float32)
        )
        np.testing.assert_array_equal(
            demos.next_observations[rows], episode["observations"][1:].astype(np.float32)
        )
        # The last action has no next state and is dropped, with its reward.
        np.testing.assert_array_equal(
            demos.actions[rows], episode["actions"][:-1].astype(np.float32)
        )
        np.testing.assert_array_equal(
            demos.rewards[rows], episode["rewards"][:-1].astype(np.float32)
        )
    assert_no_boundary_crossing(demos)


def test_from_episodes_mixed_layouts():
    demos = Demos.from_episodes([make_episode(0, 3), make_episode(1, 3, n_obs=3)])
    np.testing.assert_array_equal(demos.episode_index, [0, 0, 0, 1, 1])
    assert_no_boundary_crossing(demos)


def test_dtypes_and_shapes():
    episodes = [make_episode(0, 4), make_episode(1, 2)]
    episodes[1]["observations"] = episodes[1]["observations"].astype(
        np.int32
    )  # integers are accepted
    demos = Demos.from_episodes(episodes)
    n = 6
    assert demos.observations.dtype == np.float32 and demos.observations.shape == (n, OBS_DIM)
    assert demos.next_observations.dtype == np.float32 and demos.next_observations.shape == (
        n,
        OBS_DIM,
    )
    assert demos.actions.dtype == np.float32 and demos.actions.shape == (n, ACT_DIM)
    assert demos.episode_index.dtype == np.int64 and demos.episode_index.shape == (n,)
    assert demos.rewards.dtype == np.float32 and demos.rewards.shape == (n,)


def test_one_dimensional_actions_become_a_column():
    demos = Demos.from_episodes(
        [{"observations": np.arange(4.0)[:, None], "actions": np.arange(3.0)}]
    )
    assert demos.actions.shape == (3, 1)
    np.testing.assert_array_equal(demos.actions[:, 0], [0.0, 1.0, 2.0])


def test_rewards_optional_and_rews_alias():
    demos = Demos.from_episodes([make_episode(0, 3, rewards=False)])
    assert demos.rewards is None
    with pytest.raises(DemosError, match="no rewards"):
        demos.episode_returns()

    episode = make_episode(0, 3, rewards=False)
    episode["rews"] = [1.0, 2.0, 4.0]
    demos = Demos.from_episodes([episode])
    np.testing.assert_array_equal(demos.rewards, [1.0, 2.0, 4.0])
    np.testing.assert_allclose(demos.episode_returns(), [7.0])


def test_rewards_on_some_episodes_only_is_an_error():
    with pytest.raises(DemosError, match="every episode or no episode"):
        Demos.from_episodes([make_episode(0, 3), make_episode(1, 3, rewards=False)])


@pytest.mark.parametrize("n_rewards", [2, 4])  # 3 transitions: too few, or one too many
def test_rewards_of_another_length_than_the_episode_are_an_error(n_rewards):
    episode = make_episode(0, 3)
    episode["rewards"] = np.zeros(n_rewards)
    with pytest.raises(DemosError, match=f"episode 0 has {n_rewards} rewards for 3 transitions"):
        Demos.from_episodes([episode])


def test_episode_returns():
    demos = Demos.from_episodes([make_episode(0, 3), make_episode(1, 2)])
    np.testing.assert_allclose(demos.episode_returns(), [-(0 + 1 + 2), -(10 + 11)])


# ---------------------------------------------------------------------- from_arrays
def test_from_arrays_defaults_to_one_episode():
    rng = np.random.default_rng(0)
    obs, act, nxt = rng.normal(size=(5, 3)), rng.normal(size=(5, 2)), rng.normal(size=(5, 3))
    demos = Demos.from_arrays(obs, act, nxt)
    assert demos.n_episodes == 1
    np.testing.assert_array_equal(demos.episode_index, np.zeros(5))
    np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
    np.testing.assert_array_equal(demos.actions, act.astype(np.float32))
    np.testing.assert_array_equal(demos.next_observations, nxt.astype(np.float32))
    assert demos.rewards is None


def test_from_arrays_with_index_and_rewards():
    rng = np.random.default_rng(1)
    demos = Demos.from_arrays(
        rng.normal(size=(4, 3)),
        rng.normal(size=(4, 2)),
        rng.normal(size=(4, 3)),
        episode_index=[0, 0, 1, 1],
        rewards=[1, 2, 3, 4],
    )
    assert demos.n_episodes == 2
    np.testing.assert_array_equal(demos.rewards, np.array([1, 2, 3, 4], dtype=np.float32))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"actions": np.zeros((4, 2))}, "same number of transitions"),
        ({"next_observations": np.zeros((5, 4))}, "next_observations have dim 4"),
        ({"episode_index": [0, 0, -1, 1, 1]}, "episode_index must be >= 0"),
        ({"rewards": np.zeros(3)}, "same number of transitions"),
        (
            {
                "observations": np.zeros((0, 3)),
                "actions": np.zeros((0, 2)),
                "next_observations": np.zeros((0, 3)),
            },
            "empty",
        ),
        ({"observations": np.zeros((5, 3, 1))}, "shape"),
    ],
)
def test_from_arrays_errors(kwargs, message):
    arrays = {
        "observations": np.zeros((5, 3)),
        "actions": np.zeros((5, 2)),
        "next_observations": np.zeros((5, 3)),
    }
    arrays.update(kwargs)
    with pytest.raises(DemosError, match=message):
        Demos.from_arrays(**arrays)


# ---------------------------------------------------------------------- from_imitation (duck typed)


def test_from_imitation_trajectories_with_rewards():
    episodes = [make_episode(0, 4), make_episode(1, 2)]
    trajectories = [
        FakeTrajectory(e["observations"], e["actions"], rews=e["rewards"]) for e in episodes
    ]
    demos = Demos.from_imitation(trajectories)
    reference = Demos.from_episodes(episodes)
    for name in ("observations", "actions", "next_observations", "episode_index", "rewards"):
        np.testing.assert_array_equal(getattr(demos, name), getattr(reference, name))
    assert_no_boundary_crossing(demos)


def test_from_imitation_trajectories_without_rewards():
    episode = make_episode(0, 3)
    demos = Demos.from_imitation([FakeTrajectory(episode["observations"], episode["actions"])])
    assert demos.rewards is None
    assert len(demos) == 3


def _chained(lengths, seed=0):
    """Transitions of consecutive episodes whose next_obs[i] == obs[i + 1] inside each one."""
    rng = np.random.default_rng(seed)
    obs, nxt = [], []
    for length in lengths:
        states = rng.normal(size=(length + 1, 3))
        obs.append(states[:-1])
        nxt.append(states[1:])
    return np.concatenate(obs), np.concatenate(nxt)


def test_from_imitation_transitions_episodes_end_after_done():
    obs, nxt = _chained([3, 2, 1])
    acts = np.random.default_rng(1).normal(size=(6, 2))
    dones = np.array([False, False, True, False, True, True])
    demos = Demos.from_imitation(FakeTransitions(obs, acts, nxt, dones))
    np.testing.assert_array_equal(demos.episode_index, [0, 0, 0, 1, 1, 2])
    assert demos.n_episodes == 3
    np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
    np.testing.assert_array_equal(demos.actions, acts.astype(np.float32))
    np.testing.assert_array_equal(demos.next_observations, nxt.astype(np.float32))


def test_from_imitation_rejects_other_objects():
    with pytest.raises(DemosError, match="expected imitation Transitions"):
        Demos.from_imitation({"obs": np.zeros((3, 2))})


def test_from_imitation_transitions_split_at_discontinuities_without_dones():
    """Flattened trajectories with terminal=False have no done: the cut shows as a jump."""
    obs, nxt = _chained([3, 2, 4])
    acts = np.zeros((9, 2))
    demos = Demos.from_imitation(FakeTransitions(obs, acts, nxt, np.zeros(9, bool)))
    np.testing.assert_array_equal(demos.episode_index, [0, 0, 0, 1, 1, 2, 2, 2, 2])
    assert demos.n_episodes == 3 and demos.action_executed is None


def test_from_imitation_reads_executed_actions_from_infos():
    obs, nxt = _chained([4])
    acts = np.arange(8, dtype=np.float32).reshape(4, 2)
    infos = [
        {"executed_action": acts[0].tolist()},  # the label was executed
        {"executed_action": [9.0, 9.0]},  # the learner's action was
        {},  # no record: counts as executed
        {"executed_action": (acts[3] + 1e-8).tolist()},
    ]
    demos = Demos.from_imitation(FakeTransitions(obs, acts, nxt, np.zeros(4, bool), infos))
    np.testing.assert_array_equal(demos.action_executed, [True, False, True, True])
    episodes = [make_episode(0, 2), make_episode(1, 2)]
    trajectories = [
        FakeTrajectory(episodes[0]["observations"], episodes[0]["actions"]),
        FakeTrajectory(
            episodes[1]["observations"],
            episodes[1]["actions"],
            infos=[{"executed_action": [5.0, 5.0]}, {}],
        ),
    ]
    demos = Demos.from_imitation(trajectories)
    np.testing.assert_array_equal(demos.action_executed, [True, True, False, True])


def test_action_executed_survives_selection_and_save(tmp_path):
    demos = Demos.from_episodes([make_episode(0, 3), make_episode(1, 2)])
    demos = Demos.from_arrays(
        demos.observations,
        demos.actions,
        demos.next_observations,
        demos.episode_index,
        action_executed=[True, False, True, False, True],
    )
    np.testing.assert_array_equal(demos.select_episodes([1]).action_executed, [False, True])
    demos.save(tmp_path / "d.npz")
    np.testing.assert_array_equal(
        Demos.load(tmp_path / "d.npz").action_executed, demos.action_executed
    )
    with pytest.raises(DemosError, match="same number of transitions"):
        Demos.from_arrays(
            demos.observations, demos.actions, demos.next_observations, None, None, None, [True]
        )


def test_learn_from_demos_takes_imitation_trajectories():
    episodes = [make_episode(0, 4), make_episode(1, 3)]
    trajectories = [FakeTrajectory(e["observations"], e["actions"]) for e in episodes]
    policy = BC(box(OBS_DIM), box(ACT_DIM), hidden_dim=16, n_layers=2, seed=0)
    log = policy.learn_from_demos(trajectories, n_epochs=2, val_demos=trajectories[:1])
    assert log[-1]["steps"] == 2 and "val_loss" in log[-1]


# ---------------------------------------------------------------------- persistence
def assert_demos_equal(a: Demos, b: Demos) -> None:
    for name in ("observations", "actions", "next_observations", "episode_index"):
        got, expected = getattr(a, name), getattr(b, name)
        assert got.dtype == expected.dtype
        np.testing.assert_array_equal(got, expected)
    if b.rewards is None:
        assert a.rewards is None
    else:
        np.testing.assert_array_equal(a.rewards, b.rewards)


@pytest.mark.parametrize("rewards", [True, False])
def test_save_load_round_trip_is_exact(tmp_path, rewards):
    rng = np.random.default_rng(2)
    episodes = [
        {
            "observations": rng.normal(size=(n + 1, 3)),
            "actions": rng.normal(size=(n, 2)),
            **({"rewards": rng.normal(size=n)} if rewards else {}),
        }
        for n in (3, 5, 2)
    ]
    demos = Demos.from_episodes(episodes)
    path = tmp_path / "demos.npz"
    demos.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.npz"]  # no temp file left
    loaded = Demos.load(path)
    assert_demos_equal(loaded, demos)
    # The file is a plain npz without pickles.
    with np.load(path, allow_pickle=False) as data:
        assert set(data.files) >= {"observations", "actions", "next_observations", "episode_index"}


def test_save_overwrites(tmp_path):
    path = tmp_path / "demos.npz"
    Demos.from_episodes([make_episode(0, 3)]).save(path)
    second = Demos.from_episodes([make_episode(1, 5), make_episode(2, 2)])
    second.save(path)
    assert_demos_equal(Demos.load(path), second)


def test_load_npz_that_is_not_demos(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, weights=np.zeros(3))
    with pytest.raises(DemosError, match="not an sb3_decil demos file"):
        Demos.load(path)


def test_load_garbage_file(tmp_path):
    path = tmp_path / "garbage.npz"
    path.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(DemosError, match="could not read demos .* not an .npz archive, or a trunc"):
        Demos.load(path)


def test_load_policy_checkpoint_as_demos_names_load_policy(tmp_path):
    path = tmp_path / "bc.safetensors"
    demos = Demos.from_episodes([make_episode(0, 10), make_episode(1, 10)])
    policy = BC(box(OBS_DIM), box(ACT_DIM), hidden_dim=8, n_layers=1, seed=0)
    policy.learn_from_demos(demos, n_epochs=1)
    policy.save(path)
    with pytest.raises(
        DemosError, match="looks like a policy checkpoint .read those with load_policy"
    ):
        Demos.load(path)


def test_load_npy_file(tmp_path):
    path = tmp_path / "array.npy"
    np.save(path, np.zeros((3, 3)))
    with pytest.raises(DemosError, match="not an .npz archive"):
        Demos.load(path)


def test_load_truncated_file(tmp_path):
    path = tmp_path / "demos.npz"
    Demos.from_episodes([make_episode(0, 10), make_episode(1, 10)]).save(path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DemosError, match="could not read demos"):
        Demos.load(path)


def test_load_missing_file(tmp_path):
    with pytest.raises(DemosError, match="could not read demos"):
        Demos.load(tmp_path / "nope.npz")


def test_load_npz_with_object_array(tmp_path):
    path = tmp_path / "pickled.npz"
    arrays = {
        "observations": np.array([{"a": 1}], dtype=object),
        "actions": np.zeros(1),
        "next_observations": np.zeros(1),
        "episode_index": np.zeros(1),
    }
    np.savez(path, **arrays)
    with pytest.raises(DemosError, match="could not read demos"):
        Demos.load(path)


# ---------------------------------------------------------------------- split, len, repr, states
def five_episode_demos() -> Demos:
    return Demos.from_episodes([make_episode(e, 2 + e) for e in range(5)])


def test_split_without_seed_takes_last_episodes():
    demos = five_episode_demos()
    train, val = demos.split(val_episodes=2)
    assert train.n_episodes == 3 and val.n_episodes == 2
    assert origin_episodes(train) == {0, 1, 2}
    assert origin_episodes(val) == {3, 4}
    assert len(train) + len(val) == len(demos)
    # Episodes are renumbered 0..k-1 and stay whole.
    np.testing.assert_array_equal(np.unique(val.episode_index), [0, 1])
    np.testing.assert_array_equal(np.bincount(val.episode_index), [2 + 3, 2 + 4])
    assert_no_boundary_crossing(train)
    assert_no_boundary_crossing(val)


def test_split_with_seed_is_by_episode_and_reproducible():
    demos = five_episode_demos()
    train, val = demos.split(val_episodes=2, seed=7)
    assert train.n_episodes == 3 and val.n_episodes == 2
    assert origin_episodes(train).isdisjoint(origin_episodes(val))
    assert origin_episodes(train) | origin_episodes(val) == set(range(5))
    assert len(train) + len(val) == len(demos)
    # Each part keeps every transition of its episodes.
    for part in (train, val):
        for original in origin_episodes(part):
            rows = np.floor(part.observations[:, 0] / 100.0) == original
            assert rows.sum() == 2 + original
    train2, val2 = demos.split(val_episodes=2, seed=7)
    assert_demos_equal(train2, train)
    assert_demos_equal(val2, val)
    # Different seeds draw different validation episodes (10 possible pairs, 10 seeds).
    drawn = {frozenset(origin_episodes(demos.split(2, seed=s)[1])) for s in range(10)}
    assert len(drawn) > 1


@pytest.mark.parametrize("val_episodes", [0, 5, 6])
def test_split_invalid_sizes(val_episodes):
    with pytest.raises(DemosError, match="val_episodes must be between 1 and 4"):
        five_episode_demos().split(val_episodes=val_episodes)


def test_select_episodes_unknown_id():
    with pytest.raises(DemosError, match=r"unknown episode ids \[9\] \(these demos have 0, 1, 2"):
        five_episode_demos().select_episodes([0, 9])


def test_one_episode_cannot_be_split():
    one = five_episode_demos().select_episodes([2])
    with pytest.raises(DemosError, match="split needs at least 2 episodes.*these demos have 1"):
        one.split(val_episodes=1)


@pytest.mark.parametrize(
    "episodes, message",
    [
        (np.array([True, False, True, False, False]), "boolean mask"),  # once read as ids 1, 0, 1
        ([], "episodes is empty"),
        (1, "1-D sequence of int"),
        ([[0, 1]], "1-D sequence of int"),
        ([0.5], "1-D sequence of int"),
    ],
)
def test_select_episodes_refuses_what_is_no_list_of_ids(episodes, message):
    with pytest.raises(DemosError, match=message):
        five_episode_demos().select_episodes(episodes)


def test_an_id_given_twice_is_copied_as_two_episodes():
    demos = five_episode_demos()
    twice = demos.select_episodes([1, 1])
    assert twice.n_episodes == 2 and len(twice) == 2 * 3
    np.testing.assert_array_equal(twice.episode_index, [0, 0, 0, 1, 1, 1])
    assert len(twice.states()) == 2 * (3 + 1)  # two episodes' states, not one 6-step episode


def test_demos_changed_after_construction_are_checked_again():
    from sb3_decil.data.demos import as_demos

    demos = five_episode_demos()
    demos.observations[0, 0] = np.nan
    with pytest.raises(DemosError, match="observations contains NaN"):
        as_demos(demos)  # what every learn_from_demos calls first
    demos = five_episode_demos()
    demos.actions = demos.actions[:5]
    with pytest.raises(DemosError, match="same number of transitions"):
        demos.checked()


def test_saving_demos_that_no_longer_pass_the_checks_keeps_the_old_file(tmp_path):
    path = tmp_path / "demos.npz"
    good = five_episode_demos()
    good.save(path)
    bad = five_episode_demos()
    bad.observations[0, 0] = np.nan
    with pytest.raises(DemosError, match="observations contains NaN"):
        bad.save(path)
    np.testing.assert_array_equal(Demos.load(path).observations, good.observations)


def test_len_and_repr():
    demos = Demos.from_episodes([make_episode(0, 4), make_episode(1, 6)])
    assert len(demos) == 10
    text = repr(demos)
    assert "n_episodes=2" in text
    assert "n_transitions=10" in text
    assert "obs_dim=3" in text and "act_dim=2" in text


def test_states_returns_every_visited_state_once():
    episodes = [make_episode(0, 4), make_episode(1, 2), make_episode(2, 3)]
    demos = Demos.from_episodes(episodes)
    states = demos.states()
    visited = np.concatenate([e["observations"] for e in episodes]).astype(np.float32)
    assert states.shape == (len(demos) + demos.n_episodes, OBS_DIM)
    assert len(np.unique(states, axis=0)) == len(states)  # no state twice
    np.testing.assert_array_equal(np.unique(states, axis=0), np.unique(visited, axis=0))


# ---------------------------------------------------------------------- collect
def test_collect_is_reproducible_per_seed():
    env = gymnasium.make("sb3_decil/Intersection-v0")
    expert = IntersectionExpert()
    first = Demos.collect(env, expert, n_episodes=2, seed=3)
    again = Demos.collect(env, IntersectionExpert(), n_episodes=2, seed=3)
    other = Demos.collect(env, expert, n_episodes=2, seed=4)

    assert first.n_episodes == 2 and first.obs_dim == 4 and first.act_dim == 2
    assert first.rewards is not None and len(first.episode_returns()) == 2
    assert_demos_equal(again, first)
    assert not np.array_equal(other.observations, first.observations)
    assert not np.array_equal(other.actions, first.actions)
    first.check_spaces(env.observation_space, env.action_space)
    # Rollouts are chained: x_{t+1} of a step is x_t of the next step of the same episode.
    same = first.episode_index[1:] == first.episode_index[:-1]
    np.testing.assert_array_equal(first.next_observations[:-1][same], first.observations[1:][same])
    env.close()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_episodes": 0}, "n_episodes must be an int >= 1, got 0"),
        ({"n_episodes": 1.5}, "n_episodes must be an int >= 1, got 1.5"),
        ({"n_episodes": True}, "n_episodes must be an int >= 1, got True"),
        ({"n_episodes": 1, "seed": -1}, "seed must be an int >= 0, got -1"),
        ({"n_episodes": 1, "seed": "3"}, "seed must be an int >= 0"),
    ],
)
def test_collect_checks_its_arguments(kwargs, message):
    env = gymnasium.make("sb3_decil/Intersection-v0")
    with pytest.raises(DemosError, match=message):
        Demos.collect(env, IntersectionExpert(), **kwargs)
    env.close()
    with pytest.raises(TypeError, match="env must be a Gymnasium env or id"):
        Demos.collect(object(), IntersectionExpert(), n_episodes=1)


def test_collect_takes_an_env_id():
    env = gymnasium.make("sb3_decil/Intersection-v0")
    by_env = Demos.collect(env, IntersectionExpert(), n_episodes=2, seed=3)
    by_id = Demos.collect("sb3_decil/Intersection-v0", IntersectionExpert(), n_episodes=2, seed=3)
    assert_demos_equal(by_id, by_env)


# ---------------------------------------------------------------------- validation errors
def test_empty_episode_list():
    with pytest.raises(DemosError, match="no episodes"):
        Demos.from_episodes([])


def test_episode_with_mismatched_lengths():
    episode = {"observations": np.zeros((7, 3)), "actions": np.zeros((4, 2))}
    with pytest.raises(DemosError, match="episode 1 has 7 observations and 4 actions"):
        Demos.from_episodes([make_episode(0, 3), episode])


def test_episode_without_complete_transition():
    with pytest.raises(DemosError, match="no complete transition"):
        Demos.from_episodes([{"observations": np.zeros((1, 3)), "actions": np.zeros((1, 2))}])


def test_episode_that_is_not_a_dict():
    with pytest.raises(DemosError, match="episode 0 must be a dict"):
        Demos.from_episodes([(np.zeros((3, 3)), np.zeros((2, 2)))])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", ["observations", "actions"])
def test_non_finite_values(field, bad):
    episode = make_episode(0, 4)
    episode[field][2, 1] = bad
    with pytest.raises(
        DemosError, match=rf"episode 0 {field} contains NaN or inf \(first at row 2, column 1\)"
    ):
        Demos.from_episodes([episode])


def test_non_finite_values_in_from_arrays():
    obs = np.zeros((3, 3))
    nxt = np.zeros((3, 3))
    nxt[1, 0] = np.nan
    with pytest.raises(DemosError, match="next_observations contains NaN"):
        Demos.from_arrays(obs, np.zeros((3, 2)), nxt)


@pytest.mark.parametrize(
    "value",
    [
        np.array([["a", "b", "c"]] * 4),
        np.array([[object()] * 3] * 4, dtype=object),
        np.zeros((4, 3), dtype=complex),
    ],
    ids=["str", "object", "complex"],
)
def test_non_numeric_dtype(value):
    with pytest.raises(DemosError, match="must be a numeric array"):
        Demos.from_episodes([{"observations": value, "actions": np.zeros((3, 2))}])


def test_dims_differ_between_episodes():
    other_obs = {"observations": np.zeros((4, 5)), "actions": np.zeros((3, 2))}
    with pytest.raises(DemosError, match="episodes disagree on dims"):
        Demos.from_episodes([make_episode(0, 3, rewards=False), other_obs])
    other_act = {"observations": np.zeros((4, 3)), "actions": np.zeros((3, 1))}
    with pytest.raises(DemosError, match="episodes disagree on dims"):
        Demos.from_episodes([make_episode(0, 3, rewards=False), other_act])


def box(dim: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)


def test_check_spaces():
    demos = Demos.from_episodes([make_episode(0, 3)])
    demos.check_spaces(box(OBS_DIM), box(ACT_DIM))  # matching: no error
    with pytest.raises(SpaceMismatchError, match="demos have observation dim 3"):
        demos.check_spaces(box(4), box(ACT_DIM))
    with pytest.raises(SpaceMismatchError, match="demos have action dim 2"):
        demos.check_spaces(box(OBS_DIM), box(1))
    with pytest.raises(SpaceMismatchError, match="action"):
        demos.check_spaces(box(OBS_DIM), spaces.Discrete(2))


def test_learn_from_demos_checks_spaces():
    demos = Demos.from_episodes([make_episode(0, 5), make_episode(1, 5)])
    policy = BC(box(OBS_DIM + 1), box(ACT_DIM), hidden_dim=16, n_layers=2, seed=0)
    with pytest.raises(SpaceMismatchError, match="observation dim 3"):
        policy.learn_from_demos(demos, n_epochs=1)
    assert not bool(policy.obs_normalizer.fitted)  # nothing was fitted on the bad data

    policy = BC(box(OBS_DIM), box(ACT_DIM), hidden_dim=16, n_layers=2, seed=0)
    bad_val = Demos.from_arrays(
        np.zeros((3, OBS_DIM)), np.zeros((3, ACT_DIM + 1)), np.zeros((3, OBS_DIM))
    )
    with pytest.raises(SpaceMismatchError, match="action dim 3"):
        policy.learn_from_demos(demos, n_epochs=1, val_demos=bad_val)


def test_learn_from_demos_needs_demos():
    policy = BC(box(OBS_DIM), box(ACT_DIM), hidden_dim=16, n_layers=2, seed=0)
    with pytest.raises(TypeError, match="demos must be a sb3_decil.Demos"):
        policy.learn_from_demos([make_episode(0, 3)], n_epochs=1)
    with pytest.raises(DemosError, match="demos are empty: got an empty list"):
        policy.learn_from_demos([], n_epochs=1)


# ---------------------------------------------------------------------- the env id
def test_collected_demos_record_their_env_id_through_files_and_splits(tmp_path):
    demos = Demos.collect("sb3_decil/Intersection-v0", IntersectionExpert(), 3, seed=0)
    assert demos.env_id == "sb3_decil/Intersection-v0" and "env_id=" in repr(demos)
    demos.save(tmp_path / "demos.npz")
    loaded = Demos.load(tmp_path / "demos.npz")
    assert loaded.env_id == demos.env_id
    assert all(part.env_id == demos.env_id for part in loaded.split(val_episodes=1))
    assert loaded.checked().env_id == demos.env_id
    # a file written before the id was recorded (no env_id member) still loads
    arrays = {n: getattr(demos, n) for n in ("observations", "actions", "next_observations")}
    np.savez(tmp_path / "old.npz", episode_index=demos.episode_index, **arrays)
    assert Demos.load(tmp_path / "old.npz").env_id is None
    unmade = Demos.collect(_unregistered_intersection(), IntersectionExpert(), 1, seed=0)
    assert unmade.env_id is None  # an env not made by gymnasium.make has no registered id


def _unregistered_intersection():
    from sb3_decil.envs import IntersectionEnv

    return IntersectionEnv()


def test_an_env_id_in_module_form_is_refused_in_memory_and_in_files(tmp_path):
    rows = np.zeros((2, 4), np.float32)
    with pytest.raises(DemosError, match="module:Id form, which imports a module"):
        Demos.from_arrays(rows, rows[:, :2], rows, env_id="evil:Env-v0")
    with pytest.raises(DemosError, match="env id must be a string"):
        Demos.from_arrays(rows, rows[:, :2], rows, env_id=3)
    arrays = {"observations": rows, "actions": rows[:, :2], "next_observations": rows}
    np.savez(tmp_path / "numeric.npz", episode_index=np.zeros(2, np.int64), env_id=3, **arrays)
    with pytest.raises(DemosError, match="member 'env_id' must be a string"):
        Demos.load(tmp_path / "numeric.npz")
