"""The first things an engineer tries against sensor noise, and so the baselines every
filtering policy must beat: ``ObservationEMA`` (any SB3-style policy fed an exponential moving
average of its observations) and ``FrameStack`` (a policy trained on, and fed, the last few
observations; build its training data with :func:`stack_frames`). Both are recurrent in SB3's
sense: their memory travels in ``predict``'s ``state`` and restarts at ``episode_start``. The
state is ``(memory, *inner)``, where ``inner`` is the wrapped policy's own state tuple (empty for
a one-step policy), so a recurrent policy (a DeCIL filter, a nested wrapper) keeps its memory.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import DTypeLike

from sb3_decil.data.demos import Demos
from sb3_decil.deploy import episode_starts
from sb3_decil.errors import is_int


class ObservationEMA:
    """``m_t = alpha * o_t + (1 - alpha) * m_{t-1}`` (``m_0 = o_0``), then ``policy.predict(m_t)``.

    Args:
        policy: an SB3-style policy (``predict``); its spaces are exposed as this one's.
        alpha: weight of the newest observation, in (0, 1]; 1 is the policy itself.
    """

    policy: Any
    alpha: float
    observation_space: spaces.Space
    action_space: spaces.Space

    def __init__(self, policy: Any, alpha: float) -> None:
        _check_policy(policy)
        if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real):
            raise TypeError(f"alpha must be a number in (0, 1], got {alpha!r}")
        if not 0.0 < float(alpha) <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        self.policy, self.alpha = policy, float(alpha)
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Actions for (obs_dim,) or (n_envs, obs_dim) observations; ``state`` is
        ``(m, *inner)``, ``m`` of shape (n_envs, obs_dim)."""
        obs = _observation(observation, self.observation_space, np.float64)
        batch = np.atleast_2d(obs)
        previous = _previous_memory(state, batch)
        average = batch
        if previous is not None:
            average = self.alpha * batch + (1 - self.alpha) * previous
            average = _restart_at_episode_start(average, batch, episode_start)
        smoothed = average.astype(np.float32)
        return _predict_inner(
            self.policy, smoothed if obs.ndim == 2 else smoothed[0], average, state,
            episode_start, deterministic,
        )  # fmt: skip


def stacked_space(space: spaces.Box, n_frames: int) -> spaces.Box:
    """The Box of ``n_frames`` observations of the 1-D Box ``space``, oldest first."""
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"frame stacking needs a 1-D Box observation space, got {space}")
    _check_frames(n_frames)
    return spaces.Box(
        np.tile(space.low, n_frames), np.tile(space.high, n_frames), dtype=space.dtype
    )


def stack_frames(demos: Demos, n_frames: int) -> Demos:
    """Demos whose observation at step t is ``[o_{t-n+1}, ..., o_t]`` (shape (N, n * obs_dim)),
    the episode's first observation repeated before its start, and whose next observation is
    the same stack one step later; actions, episodes and the other fields are unchanged."""
    _check_frames(n_frames)
    if not isinstance(demos, Demos):
        raise TypeError(
            f"stack_frames needs Demos (episodes mark where a stack restarts), got "
            f"{type(demos).__name__}"
        )
    starts = np.flatnonzero(np.r_[True, demos.episode_index[1:] != demos.episode_index[:-1]])
    first_row = starts[np.searchsorted(starts, np.arange(len(demos)), side="right") - 1]

    def stack(rows_back: int) -> np.ndarray:
        # row of o_{t - rows_back} within its episode (clamped at the start); o_{t} is row t
        rows = np.maximum(np.arange(len(demos)) - rows_back, first_row)
        return demos.observations[rows]

    frames = [stack(back) for back in range(n_frames - 1, -1, -1)]
    next_frames = [*frames[1:], demos.next_observations]
    return Demos(
        np.concatenate(frames, axis=1),
        demos.actions,
        np.concatenate(next_frames, axis=1),
        demos.episode_index,
        demos.rewards,
        demos.successes,
        demos.action_executed,
    )


class FrameStack:
    """``policy.predict([o_{t-n+1}, ..., o_t])``, the first observation of an episode repeated
    until ``n_frames`` have been seen; ``policy`` was trained on :func:`stack_frames` demos.

    Args:
        policy: an SB3-style policy whose observations are ``n_frames`` stacked observations.
        n_frames: number of observations in the stack, >= 1.
        observation_space: the env's (unstacked) observation space, exposed as this one's.
    """

    def __init__(self, policy: Any, n_frames: int, observation_space: spaces.Box) -> None:
        _check_policy(policy)
        expected = stacked_space(observation_space, n_frames)
        if policy.observation_space.shape != expected.shape:
            raise ValueError(
                f"policy observes shape {policy.observation_space.shape}, but {n_frames} "
                f"stacked frames of {observation_space.shape} have shape {expected.shape}"
            )
        self.policy, self.n_frames = policy, int(n_frames)
        self.observation_space = observation_space
        self.action_space = policy.action_space

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Actions for (obs_dim,) or (n_envs, obs_dim) observations; ``state`` is
        ``(history, *inner)``, ``history`` of shape (n_envs, n_frames, obs_dim), oldest first."""
        obs = _observation(observation, self.observation_space, np.float32)
        batch = np.atleast_2d(obs)
        fresh = np.repeat(batch[:, None], self.n_frames, axis=1)
        previous = _previous_memory(state, fresh)
        history = fresh
        if previous is not None:
            history = np.concatenate([previous[:, 1:], batch[:, None]], axis=1)
            history = _restart_at_episode_start(history, fresh, episode_start)
        stacked = history.reshape(len(batch), -1)
        return _predict_inner(
            self.policy, stacked if obs.ndim == 2 else stacked[0], history, state,
            episode_start, deterministic,
        )  # fmt: skip


def _check_policy(policy: Any) -> None:
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must be an SB3-style policy (predict), got {policy!r}")


def _observation(observation: Any, space: spaces.Space, dtype: DTypeLike) -> np.ndarray:
    """``observation`` as an array of ``dtype``; ValueError unless it is (obs_dim,) or
    (n_envs, obs_dim) for the wrapper's (unstacked) observation ``space``."""
    obs = _as_real_array("observation", observation, dtype)
    if obs.ndim not in (1, 2) or obs.shape[-1:] != space.shape:
        raise ValueError(
            f"observation must have shape {space.shape} or (n_envs, *{space.shape}), got "
            f"{obs.shape}"
        )
    return obs


def _as_real_array(name: str, value: Any, dtype: DTypeLike) -> np.ndarray:
    """``value`` as an array of ``dtype``; ValueError naming ``name`` if it holds no numbers."""
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must hold numbers: {error}") from None


def _check_frames(n_frames: int) -> None:
    if not is_int(n_frames) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")


def _predict_inner(
    policy: Any,
    observation: np.ndarray,
    memory: np.ndarray,
    state: tuple[np.ndarray, ...] | None,
    episode_start: np.ndarray | None,
    deterministic: bool,
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """``policy``'s actions for the wrapper's ``observation``, given its own state (``state``
    past the wrapper's ``memory``) and ``episode_start``; -> (actions, ``(memory, *inner)``)."""
    inner = None if state is None or len(state) == 1 else tuple(state[1:])
    actions, inner = policy.predict(
        observation, state=inner, episode_start=episode_start, deterministic=deterministic
    )
    if inner is not None and not isinstance(inner, tuple):
        raise TypeError(
            f"the wrapped policy's state must be a tuple of arrays, got {type(inner).__name__}"
        )
    return actions, (memory, *(inner or ()))


def _previous_memory(state: tuple[np.ndarray, ...] | None, fresh: np.ndarray) -> np.ndarray | None:
    """``state[0]`` as an array of ``fresh``'s shape and dtype (None without a state)."""
    if state is None:
        return None
    previous = _as_real_array("state", state[0], fresh.dtype)
    if previous.shape != fresh.shape:
        raise ValueError(f"state must have shape {fresh.shape}, got {previous.shape}")
    return previous


def _restart_at_episode_start(
    updated: np.ndarray, fresh: np.ndarray, episode_start: np.ndarray | None
) -> np.ndarray:
    """``updated`` (n_envs, ...) with the rows of the envs whose episode starts set to
    ``fresh``'s (``episode_start``: (n_envs,) bools or a scalar; None: no starts)."""
    if episode_start is None:  # most steps of an SB3 loop: nothing to restart
        return updated
    starts = episode_starts(episode_start, len(updated))
    return np.where(starts.reshape(-1, *[1] * (updated.ndim - 1)), fresh, updated)
