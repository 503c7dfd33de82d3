"""ObservationEMA and FrameStack: the moving-average and history baselines against sensor noise."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from sb3_decil import BC, Demos
from sb3_decil.smoothing import FrameStack, ObservationEMA, stack_frames, stacked_space
from tests.helpers import box_space


class Echo:
    """Returns its observation as the action."""

    observation_space = box_space(2)
    action_space = box_space(2)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.asarray(observation), None


def test_average_recursion_and_restart():
    policy = ObservationEMA(Echo(), alpha=0.25)
    first, state = policy.predict(np.array([[4.0, 0.0], [0.0, 8.0]]))
    np.testing.assert_allclose(first, [[4, 0], [0, 8]])
    second, state = policy.predict(np.zeros((2, 2)), state=state, episode_start=np.array([0, 1]))
    np.testing.assert_allclose(second, [[3, 0], [0, 0]])  # env 1 restarted
    single, _ = ObservationEMA(Echo(), alpha=1.0).predict(
        np.array([1.0, 2.0]), state=(np.zeros((1, 2)),)
    )
    np.testing.assert_allclose(single, [1, 2])


def test_bad_alpha_and_state():
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\]"):
        ObservationEMA(Echo(), alpha=0.0)
    with pytest.raises(ValueError, match="state must have shape"):
        ObservationEMA(Echo(), 0.5).predict(np.zeros((2, 2)), state=(np.zeros((3, 2)),))


class StackEcho(Echo):
    """Returns its (3 x 2 stacked) observation."""

    observation_space = box_space(6)


def _two_episodes() -> Demos:
    obs = np.arange(10, dtype=np.float32).reshape(5, 2)  # rows 0-2 episode 0, rows 3-4 episode 1
    return Demos.from_arrays(obs, np.zeros((5, 1)), obs + 100, np.array([0, 0, 0, 1, 1]))


def test_stack_frames_repeats_the_first_observation_and_never_crosses_episodes():
    stacked = stack_frames(_two_episodes(), 3)
    np.testing.assert_array_equal(stacked.observations[0], [0, 1, 0, 1, 0, 1])
    np.testing.assert_array_equal(stacked.observations[2], [0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(stacked.observations[3], [6, 7, 6, 7, 6, 7])  # episode 1
    np.testing.assert_array_equal(stacked.next_observations[2], [2, 3, 4, 5, 104, 105])
    np.testing.assert_array_equal(stacked.next_observations[3], [6, 7, 6, 7, 106, 107])
    np.testing.assert_array_equal(
        stack_frames(_two_episodes(), 1).observations, _two_episodes().observations
    )


def test_frame_stack_matches_the_training_stacks_and_restarts():
    policy = FrameStack(StackEcho(), 3, box_space(2))
    first, state = policy.predict(np.array([[0.0, 1.0], [6.0, 7.0]]))
    np.testing.assert_array_equal(first, [[0, 1, 0, 1, 0, 1], [6, 7, 6, 7, 6, 7]])
    second, state = policy.predict(np.array([[2.0, 3.0], [8.0, 9.0]]), state, np.array([0, 1]))
    np.testing.assert_array_equal(second, [[0, 1, 0, 1, 2, 3], [8, 9, 8, 9, 8, 9]])
    third, _ = policy.predict(np.array([[4.0, 5.0], [1.0, 1.0]]), state, np.array([0, 0]))
    np.testing.assert_array_equal(third[0], stack_frames(_two_episodes(), 3).observations[2])


def test_frame_stack_errors_name_the_problem():
    with pytest.raises(ValueError, match="n_frames must be a positive integer"):
        stacked_space(box_space(2), 0)
    with pytest.raises(ValueError, match=r"policy observes shape \(6,\)"):
        FrameStack(StackEcho(), 2, box_space(2))
    with pytest.raises(ValueError, match="state must have shape"):
        FrameStack(StackEcho(), 3, box_space(2)).predict(np.zeros(2), (np.zeros((1, 2, 2)),))


def test_bc_on_stacked_frames_learns_from_the_history():
    # the action is the previous observation: only a policy that sees the history can fit it
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(400, 1)).astype(np.float32)
    actions = np.r_[obs[:1], obs[:-1]]
    demos = Demos.from_arrays(obs, actions, np.r_[obs[1:], obs[:1]], np.zeros(400, np.int64))
    errors = {}
    for n_frames in (1, 2):
        space = stacked_space(box_space(1), n_frames)
        bc = BC(space, spaces.Box(-5.0, 5.0, (1,), np.float32), seed=0, hidden_dim=32, n_layers=2)
        bc.learn_from_demos(stack_frames(demos, n_frames), n_epochs=300)
        policy, state, predicted = FrameStack(bc, n_frames, box_space(1)), None, []
        for o in obs[:100]:
            action, state = policy.predict(o, state)
            predicted.append(action[0])
        errors[n_frames] = float(np.mean(np.abs(np.array(predicted) - actions[:100, 0])))
    assert errors[2] < 0.3 * errors[1], errors


class Counter(Echo):
    """A recurrent policy: its action counts the steps since its episode started."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        batch = np.atleast_2d(observation)
        count = np.zeros(len(batch)) if state is None else state[0] + 1
        if episode_start is not None:
            count = np.where(np.asarray(episode_start, bool), 0, count)
        return np.repeat(count[:, None], 2, axis=1), (count,)


@pytest.mark.parametrize(
    "wrap",
    [lambda p: ObservationEMA(p, alpha=1.0), lambda p: FrameStack(p, 1, box_space(2))],
    ids=["ema", "frame-stack"],
)
def test_a_recurrent_policy_keeps_its_memory_inside_a_wrapper(wrap):
    wrapped, inner = wrap(Counter()), Counter()
    obs, state, inner_state = np.zeros((2, 2)), None, None
    for starts in ([1, 1], [0, 0], [0, 1], [0, 0]):
        actions, state = wrapped.predict(obs, state, np.array(starts))
        expected, inner_state = inner.predict(obs, inner_state, np.array(starts))
        np.testing.assert_array_equal(actions, expected)  # the policy itself, as documented
    np.testing.assert_array_equal(actions[:, 0], [3, 1])
    assert len(state) == 2  # (the wrapper's memory, the inner policy's count)


def test_wrapper_arguments_are_checked():
    with pytest.raises(TypeError, match="alpha must be a number"):
        ObservationEMA(Echo(), alpha=None)
    with pytest.raises(TypeError, match="policy must be an SB3-style policy"):
        ObservationEMA(None, 0.5)
    with pytest.raises(TypeError, match="policy must be an SB3-style policy"):
        FrameStack("bc", 3, box_space(2))
    for n_frames in (2.0, None, True):
        with pytest.raises(ValueError, match="n_frames must be a positive integer"):
            stack_frames(_two_episodes(), n_frames)
    with pytest.raises(TypeError, match="stack_frames needs Demos.*got ndarray"):
        stack_frames(_two_episodes().observations, 2)
    for wrapper in (ObservationEMA(Echo(), 0.5), FrameStack(StackEcho(), 3, box_space(2))):
        with pytest.raises(ValueError, match=r"observation must have shape \(2,\) or"):
            wrapper.predict(np.zeros(5))
        with pytest.raises(ValueError, match="observation must hold numbers"):
            wrapper.predict(["a", "b"])
        with pytest.raises(ValueError, match="state must hold numbers"):
            wrapper.predict(np.zeros(2), state=(["a", "b"],))
    with pytest.raises(ValueError, match=r"episode_start must have shape \(2,\)"):
        ObservationEMA(Echo(), 0.5).predict(
            np.zeros((2, 2)), state=(np.zeros((2, 2)),), episode_start=np.array([1, 0, 1])
        )
