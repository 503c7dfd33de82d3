"""Time order inside an episode survives every data path: interleaved VecEnv episodes regrouped,
splits and selections, imitation's Trajectory objects, frame stacks and RecurrentBC windows
(training and run time), and a save/load round trip.

Every observation tells where it comes from, ``[code, t]`` (``code`` names the episode, ``t`` is
its step), and the recorded action is the observation itself, so each check is exact: inside an
episode, row t holds ``[code, t]``, its next state ``[code, t + 1]``, its action ``[code, t]`` and
its reward ``t + 1``, and the next row is step ``t + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_decil import Demos, RecurrentBC
from sb3_decil.policies.recurrent_bc import window_rows
from sb3_decil.smoothing import FrameStack, stack_frames
from tests.helpers import TINY, FakeTrajectory, FakeTransitions, box_space

EPISODE_LENGTHS = ((3, 6), (5, 2), (7, 4))
"""Per sub-env, the lengths of its successive episodes (cycled): they end at different steps."""
N_STEPS = 24
"""VecEnv steps recorded: 72 transitions in 18 episodes, 3 of them cut by the end."""


class CountingEnv(gym.Env):
    """Observation ``[code, t]``, ``code = 1000 * (env_number + 1) + k`` for this env's k-th
    episode; reward t after step t; episodes last ``lengths[k % len(lengths)]`` steps."""

    observation_space = box_space(2)
    action_space = box_space(2)

    def __init__(self, env_number: int, lengths: tuple[int, ...]) -> None:
        self.env_number, self.lengths = env_number, lengths
        self.episodes_started, self.t, self.code = 0, 0, 0

    def _observation(self) -> np.ndarray:
        return np.array([self.code, self.t], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.code = 1000 * (self.env_number + 1) + self.episodes_started
        self.length = self.lengths[self.episodes_started % len(self.lengths)]
        self.episodes_started += 1
        self.t = 0
        return self._observation(), {}

    def step(self, action):
        self.t += 1
        return self._observation(), float(self.t), self.t >= self.length, False, {}


def counting_venv() -> DummyVecEnv:
    return DummyVecEnv([lambda i=i, n=n: CountingEnv(i, n) for i, n in enumerate(EPISODE_LENGTHS)])


@dataclass
class VecEnvRecord:
    """The transitions of a VecEnv loop in the order they happened (episodes interleaved)."""

    observations: np.ndarray
    actions: np.ndarray
    next_observations: np.ndarray
    episode_index: np.ndarray
    rewards: np.ndarray
    seen: list[np.ndarray]
    """Per step, what the policy returned (``policy``'s actions for every env)."""
    states: list[tuple[np.ndarray, ...]]
    """Per step, the state ``policy.predict`` returned."""


def record_vec_env(policy=None, n_steps: int = N_STEPS) -> VecEnvRecord:
    """Run ``counting_venv`` for ``n_steps``, the action of each env its observation, feeding
    ``policy.predict`` (when given) its state and SB3's ``episode_start`` flags; each
    transition is numbered by the episode it belongs to, in the order the episodes started."""
    venv = counting_venv()
    obs = venv.reset()
    n_envs = venv.num_envs
    episode_of_env = np.arange(n_envs)
    next_episode = n_envs
    starts = np.ones(n_envs, dtype=bool)
    state = None
    rows: dict[str, list] = {"obs": [], "act": [], "next": [], "episode": [], "reward": []}
    seen, states = [], []
    for _ in range(n_steps):
        if policy is not None:
            output, state = policy.predict(obs, state=state, episode_start=starts)
            seen.append(np.asarray(output))
            states.append(state)
        actions = obs.copy()
        new_obs, rewards, dones, infos = venv.step(actions)
        for env in range(n_envs):
            reached = infos[env]["terminal_observation"] if dones[env] else new_obs[env]
            rows["obs"].append(obs[env])
            rows["act"].append(actions[env])
            rows["next"].append(reached)
            rows["episode"].append(episode_of_env[env])
            rows["reward"].append(rewards[env])
            if dones[env]:
                episode_of_env[env] = next_episode
                next_episode += 1
        obs, starts = new_obs, dones
    venv.close()
    return VecEnvRecord(
        *(np.asarray(rows[key]) for key in ("obs", "act", "next", "episode", "reward")),
        seen=seen,
        states=states,
    )


def interleaved_demos(record: VecEnvRecord) -> Demos:
    return Demos.from_arrays(
        record.observations,
        record.actions,
        record.next_observations,
        record.episode_index,
        rewards=record.rewards,
    )


def assert_time_ordered(demos: Demos) -> None:
    """Every episode of ``demos`` is one block of rows, steps 0, 1, 2, ... of one code in
    order, each row's next state, action and reward those of its step."""
    index = demos.episode_index
    starts = np.r_[True, index[1:] != index[:-1]]
    assert starts.sum() == len(np.unique(index)), "an episode is split into several blocks"
    block = np.cumsum(starts) - 1
    first_row = np.flatnonzero(starts)[block]
    code, t = demos.observations[:, 0], demos.observations[:, 1]
    np.testing.assert_array_equal(code, code[first_row])  # one code per episode
    np.testing.assert_array_equal(t, np.arange(len(demos)) - first_row)  # 0, 1, 2, ...
    np.testing.assert_array_equal(demos.next_observations[:, 0], code)
    np.testing.assert_array_equal(demos.next_observations[:, 1], t + 1)
    np.testing.assert_array_equal(demos.actions, demos.observations)
    if demos.rewards is not None:
        np.testing.assert_array_equal(demos.rewards, t + 1)
    assert len(np.unique(code[starts])) == starts.sum(), "two episodes share a code"


def steps_by_code(demos: Demos) -> set[tuple[int, int]]:
    return {(int(c), int(t)) for c, t in demos.observations}


@pytest.fixture(scope="module")
def record() -> VecEnvRecord:
    return record_vec_env()


@pytest.fixture(scope="module")
def demos(record) -> Demos:
    return interleaved_demos(record)


def test_the_vec_env_record_really_interleaves_episodes_of_different_lengths(record):
    index = record.episode_index
    assert len(np.unique(index)) == 18 and len(index) == 3 * N_STEPS
    # the episodes are interleaved (many more blocks than episodes) and of unequal lengths
    assert np.count_nonzero(np.diff(index)) + 1 > 3 * 18
    assert len(set(np.bincount(index).tolist())) >= 4


def test_interleaved_vec_env_episodes_are_regrouped_in_time_order(record, demos):
    assert_time_ordered(demos)
    np.testing.assert_array_equal(np.unique(demos.episode_index), np.unique(record.episode_index))
    np.testing.assert_array_equal(demos.episode_index, np.sort(record.episode_index))
    assert steps_by_code(demos) == {(int(c), int(t)) for c, t in record.observations}
    # each episode's last visited state follows its last transition
    np.testing.assert_array_equal(demos.states()[len(demos) :, 1] - 1, [
        demos.observations[demos.episode_index == e, 1].max() for e in np.unique(demos.episode_index)
    ])  # fmt: skip


@pytest.mark.parametrize("seed", [None, 0, 1, 2])
def test_splits_keep_each_episode_whole_and_in_order(demos, seed):
    train, val = demos.split(4, seed=seed)
    assert_time_ordered(train)
    assert_time_ordered(val)
    assert steps_by_code(train).isdisjoint(steps_by_code(val))
    assert steps_by_code(train) | steps_by_code(val) == steps_by_code(demos)
    assert val.n_episodes == 4 and train.n_episodes == demos.n_episodes - 4


def test_episodes_selected_in_any_order_keep_their_steps_in_order(demos):
    ids = np.unique(demos.episode_index)
    chosen = demos.select_episodes(ids[::-1][:5])
    assert_time_ordered(chosen)
    codes = [chosen.observations[chosen.episode_index == e, 0][0] for e in range(5)]
    expected = [demos.observations[demos.episode_index == e, 0][0] for e in ids[::-1][:5]]
    assert codes == expected  # renumbered in the order given


def test_save_and_load_keep_the_order_and_regroup_an_interleaved_file(demos, record, tmp_path):
    demos.save(tmp_path / "grouped.npz")
    loaded = Demos.load(tmp_path / "grouped.npz")
    for name in ("observations", "actions", "next_observations", "episode_index", "rewards"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(demos, name))
    # a file another tool wrote in the VecEnv's step order loads grouped, in time order
    np.savez(
        tmp_path / "interleaved.npz",
        observations=record.observations,
        actions=record.actions,
        next_observations=record.next_observations,
        episode_index=record.episode_index,
        rewards=record.rewards,
    )
    assert_time_ordered(Demos.load(tmp_path / "interleaved.npz"))


def test_frame_stacks_are_the_previous_steps_of_the_same_episode(demos):
    stacked = stack_frames(demos, 3)
    frames = stacked.observations.reshape(len(demos), 3, 2)
    code, t = demos.observations[:, 0], demos.observations[:, 1]
    for back in range(3):  # frame 2 - back is step max(t - back, 0) of the same episode
        np.testing.assert_array_equal(frames[:, 2 - back, 0], code)
        np.testing.assert_array_equal(frames[:, 2 - back, 1], np.maximum(t - back, 0))
    next_frames = stacked.next_observations.reshape(len(demos), 3, 2)
    np.testing.assert_array_equal(next_frames[:, :2], frames[:, 1:])
    np.testing.assert_array_equal(next_frames[:, 2], demos.next_observations)


class StackEcho:
    """Returns the (3 stacked frames of) observations it is given."""

    observation_space = box_space(6)
    action_space = box_space(6)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.asarray(observation), None


def training_rows_by_step(demos: Demos, values: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """(code, t) of each demo row -> that row of ``values``."""
    return {(int(c), int(t)): row for (c, t), row in zip(demos.observations, values, strict=True)}


def test_frame_stack_at_run_time_sees_the_stacks_it_was_trained_on(demos):
    run = record_vec_env(FrameStack(StackEcho(), 3, box_space(2)))
    trained = training_rows_by_step(demos, stack_frames(demos, 3).observations)
    checked = 0
    for observations, stacks in zip(
        np.asarray(run.observations).reshape(N_STEPS, 3, 2), run.seen, strict=True
    ):
        for obs, stack in zip(observations, stacks, strict=True):
            np.testing.assert_array_equal(stack, trained[(int(obs[0]), int(obs[1]))])
            checked += 1
    assert checked == len(demos)


@pytest.mark.filterwarnings("ignore:RecurrentBC is not trained yet")
def test_recurrent_bc_windows_are_the_previous_steps_at_training_and_run_time(demos):
    window = 4
    rows, pad = window_rows(demos.episode_index, window)
    windows = demos.observations[rows]
    code, t = demos.observations[:, 0], demos.observations[:, 1]
    for position in range(window):  # oldest first: step max(t - (W - 1 - position), 0)
        np.testing.assert_array_equal(windows[:, position, 0], code)
        np.testing.assert_array_equal(
            windows[:, position, 1], np.maximum(t - (window - 1 - position), 0)
        )
    np.testing.assert_array_equal(pad, np.maximum(window - 1 - t, 0))
    # run time: the state after acting on step t holds the window's newest W - 1 readings
    policy = RecurrentBC(box_space(2), box_space(2), window=window, **TINY)
    run = record_vec_env(policy)
    trained = training_rows_by_step(demos, windows)
    for observations, (history,) in zip(
        run.observations.reshape(N_STEPS, 3, 2), run.states, strict=True
    ):
        for obs, held in zip(observations, history, strict=True):
            np.testing.assert_array_equal(held, trained[(int(obs[0]), int(obs[1]))][1:])


def trajectories_of(demos: Demos) -> list[FakeTrajectory]:
    """One trajectory per episode, latest-started first (imitation hands them over in the
    order they finish, shuffled)."""
    result = []
    for episode in np.unique(demos.episode_index)[::-1]:
        rows = demos.episode_index == episode
        obs = np.concatenate([demos.observations[rows], demos.next_observations[rows][-1:]])
        result.append(FakeTrajectory(obs, demos.actions[rows], rews=demos.rewards[rows]))
    return result


def test_imitation_trajectories_and_their_flattened_transitions_stay_in_order(demos):
    trajectories = trajectories_of(demos)
    from_trajectories = Demos.from_imitation(trajectories)
    assert_time_ordered(from_trajectories)
    assert from_trajectories.n_episodes == demos.n_episodes
    flat = FakeTransitions(
        np.concatenate([tr.obs[:-1] for tr in trajectories]),
        np.concatenate([tr.acts for tr in trajectories]),
        np.concatenate([tr.obs[1:] for tr in trajectories]),
        np.concatenate([np.arange(len(tr.acts)) == len(tr.acts) - 1 for tr in trajectories]),
    )
    from_transitions = Demos.from_imitation(flat)
    assert_time_ordered(from_transitions)
    for name in ("observations", "actions", "next_observations", "episode_index"):
        np.testing.assert_array_equal(
            getattr(from_transitions, name), getattr(from_trajectories, name)
        )


def test_imitations_own_vec_env_rollouts_stay_in_order():
    """imitation's ``generate_trajectories`` on the VecEnv (episodes ending at different
    steps), as Trajectories and flattened to Transitions (the imitation compat venv only)."""
    rollout = pytest.importorskip("imitation.data.rollout")
    from imitation.data.wrappers import RolloutInfoWrapper

    venv = DummyVecEnv(
        [
            lambda i=i, n=n: RolloutInfoWrapper(CountingEnv(i, n))
            for i, n in enumerate(EPISODE_LENGTHS)
        ]
    )

    def echo(observations, states, episode_starts):
        return np.asarray(observations).copy(), None

    trajectories = rollout.generate_trajectories(
        echo, venv, rollout.make_min_episodes(9), rng=np.random.default_rng(0)
    )
    venv.close()
    lengths = sorted({len(tr.acts) for tr in trajectories})
    assert len(trajectories) >= 9 and len(lengths) >= 3
    for demos in (
        Demos.from_imitation(trajectories),
        Demos.from_imitation(rollout.flatten_trajectories_with_rew(trajectories)),
    ):
        assert_time_ordered(demos)
        assert demos.n_episodes == len(trajectories)
