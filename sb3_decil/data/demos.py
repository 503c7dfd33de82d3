"""Expert demonstrations as transition arrays ``(x_t, a_t, x_{t+1})``."""

from __future__ import annotations

import contextlib
import lzma
import math
import os
import zipfile
import zlib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from gymnasium import spaces

from sb3_decil.data.rollout import (
    ExpertLike,
    check_single_env,
    rollout_episode,
    seed_expert,
    with_success_flags,
)
from sb3_decil.errors import DemosError, SpaceMismatchError, env_id_problem, is_int, short_repr
from sb3_decil.files import (
    UnreadableFileError,
    as_path,
    atomic_write,
    open_regular_file,
    starts_like_safetensors,
)

_ARRAY_FIELDS = (
    "observations",
    "actions",
    "next_observations",
    "episode_index",
    "rewards",
    "successes",
    "action_executed",
)

ENV_ID_KEY = "env_id"
"""The ``.npz`` member holding the env id the demos were collected on (absent in files written
before it was recorded, and when unknown)."""

EXECUTED_ACTION_KEY = "executed_action"
"""Info key of the action a VecEnv really executed (written by
``sb3_decil.integrations.imitation.RecordExecutedActions``); where it differs from the labelled
action (a DAgger step the learner drove), the transition's ``action_executed`` is False."""


def to_numpy(value: Any) -> Any:
    """A torch tensor as a NumPy array (detached, dense, on the CPU; a dtype NumPy lacks, such
    as bfloat16 or float8, as float32, or complex64); anything else as it is."""
    if not isinstance(value, torch.Tensor):
        return value
    tensor = value.detach().cpu()
    if tensor.is_quantized:
        tensor = tensor.dequantize()
    if tensor.layout != torch.strided:
        tensor = tensor.to_dense()
    tensor = tensor.resolve_conj().resolve_neg()
    try:
        return tensor.numpy()
    except TypeError:  # a dtype NumPy lacks
        return tensor.to(torch.complex64 if tensor.is_complex() else torch.float32).numpy()


def _as_array(name: str, value: Any) -> np.ndarray:
    """``np.asarray(value)`` (a torch tensor through :func:`to_numpy`) with ragged or
    unconvertible input as :class:`DemosError`."""
    if value is None:
        raise DemosError(f"{name} is missing (None)")
    try:
        array = np.asarray(to_numpy(value))
    except (ValueError, TypeError) as error:
        raise DemosError(
            f"{name} must be a numeric array (rectangular, one number per entry): {error}"
        ) from error
    if array.dtype == object:
        raise DemosError(
            f"{name} must be a numeric array (rectangular, one number per entry), got dtype object"
        )
    return array


def _is_real(array: np.ndarray) -> bool:
    """Bools, integers or floats (not timedelta or datetime, which NumPy counts as integers)."""
    return array.dtype.kind in "biuf"


def _as_float_matrix(name: str, value: Any) -> np.ndarray:
    """Return ``value`` as a finite float32 array of shape (N, dim >= 1) or raise
    :class:`DemosError`."""
    array = _as_array(name, value)
    if array.dtype.kind not in "iuf":
        raise DemosError(f"{name} must be a numeric array, got dtype {array.dtype}")
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[1] < 1:
        raise DemosError(f"{name} must have shape (N, dim) with dim >= 1, got shape {array.shape}")
    with np.errstate(over="ignore"):
        array = array.astype(np.float32)
    if not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0]
        raise DemosError(
            f"{name} contains NaN or inf (first at row {bad[0]}, column {bad[1]}) or values "
            "beyond float32's range"
        )
    return array


def _as_actions(name: str, value: Any) -> np.ndarray:
    """Actions as (N,) int64 when given as a 1-D array of integers (the actions of a Discrete
    space), else as :func:`_as_float_matrix` makes them (continuous actions, (N, act_dim))."""
    array = _as_array(name, value)
    if array.ndim == 1 and array.dtype.kind in "iu":
        if array.size and array.max() > np.iinfo(np.int64).max:  # uint64: would wrap around
            raise DemosError(f"{name} must be at most 2**63 - 1, got {array.max()}")
        return array.astype(np.int64)
    return _as_float_matrix(name, array)


def _as_vector(name: str, value: Any, kind: str) -> np.ndarray:
    """A (N,) per-transition array: ``kind`` is ``"float"`` (finite rewards), ``"bool"`` (flags:
    bools or 0/1 numbers) or ``"index"`` (non-negative integer values)."""
    array = _as_array(name, value)
    if array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    if array.ndim != 1:
        raise DemosError(f"{name} must have shape (N,), got shape {array.shape}")
    if not _is_real(array):
        raise DemosError(f"{name} must be numeric, got dtype {array.dtype}")
    if kind == "float":
        out = array.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise DemosError(
                f"{name} contains NaN or inf (first at row {np.argmin(np.isfinite(out))})"
            )
        return out
    if kind == "bool":
        if array.dtype != bool and not np.all(np.isin(array, (0, 1))):
            raise DemosError(f"{name} must be booleans (or 0/1), got values other than 0 and 1")
        return array.astype(bool)
    if not np.all(np.isfinite(array)) or not np.all(np.asarray(array) == np.round(array)):
        raise DemosError(f"{name} must hold integers, got non-integer values")
    if array.size and array.min() < 0:
        raise DemosError(f"{name} must be >= 0")
    if array.size and array.max() > np.iinfo(np.int64).max:  # beyond int64: wraps around
        raise DemosError(f"{name} must be at most 2**63 - 1, got {array.max()}")
    return array.astype(np.int64)


def recorded_env_id(env: Any) -> str | None:
    """The registered id of a Gymnasium env made with ``gymnasium.make`` (``env.spec.id``),
    None for an env made otherwise."""
    spec = getattr(env, "spec", None)
    env_id = getattr(spec, "id", None)
    return env_id if isinstance(env_id, str) and env_id_problem(env_id) is None else None


def check_collection(n_episodes: Any, seed: Any, seed_optional: bool = True) -> None:
    """DemosError unless ``n_episodes`` is an int >= 1 and ``seed`` an int >= 0 (or None
    where ``seed_optional``): the arguments of every demo collection."""
    for name, value, low in (("n_episodes", n_episodes, 1), ("seed", seed, 0)):
        if value is None and name == "seed" and seed_optional:
            continue
        if not is_int(value) or value < low:
            raise DemosError(f"{name} must be an int >= {low}, got {value!r}")


class Demos:
    """Expert transitions, never crossing an episode boundary.

    Attributes:
        observations: (N, obs_dim) float32, the states x_t.
        actions: (N, act_dim) float32, the expert actions a_t; or (N,) int64 for a Discrete
            action space (the actions as the env takes them, ``start`` included). A 1-D
            array of integers is read as discrete actions, any other array as continuous ones.
        next_observations: (N, obs_dim) float32, the states x_{t+1} reached from x_t.
        episode_index: (N,) int64 >= 0, the episode each transition belongs to (ids as given;
            ``collect``, ``from_episodes`` and ``select_episodes`` number them 0..n_episodes-1).
        rewards: (N,) float32 or None, the reward of each transition when known.
        successes: (N,) bool or None, the environment's success flag after each transition
            (e.g. MetaWorld's ``info["success"]`` for the step x_t -> x_{t+1}) when known.
        action_executed: (N,) bool or None, whether x_{t+1} was reached by executing a_t.
            False marks a DAgger step where the learner's action was executed and a_t is only
            the expert's label: policies then learn next-state targets from the other rows
            only (actions from all). None: every transition was.
        env_id: the registered Gymnasium id of the env the demos come from (``collect`` and
            ``collect_demos`` record it; saved in the ``.npz``), or None when unknown.
            ``learn_from_demos`` gives it to a policy that has none and ``sb3-decil train``
            trains for it. Never in ``gymnasium.make``'s ``module:Id`` form (DemosError).
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray,
        episode_index: np.ndarray,
        rewards: np.ndarray | None = None,
        successes: np.ndarray | None = None,
        action_executed: np.ndarray | None = None,
        env_id: str | None = None,
    ) -> None:
        if env_id is not None and (problem := env_id_problem(env_id)) is not None:
            raise DemosError(f"env_id: {problem}")
        self.env_id = env_id
        self.observations = _as_float_matrix("observations", observations)
        self.actions = _as_actions("actions", actions)
        self.next_observations = _as_float_matrix("next_observations", next_observations)
        self.episode_index = _as_vector("episode_index", episode_index, "index")
        self.rewards = None if rewards is None else _as_vector("rewards", rewards, "float")
        self.successes = None if successes is None else _as_vector("successes", successes, "bool")
        self.action_executed = (
            None
            if action_executed is None
            else _as_vector("action_executed", action_executed, "bool")
        )
        n = len(self.observations)
        if n == 0:
            raise DemosError("demos are empty: at least one transition is needed")
        lengths = {
            "observations": n,
            "actions": len(self.actions),
            "next_observations": len(self.next_observations),
            "episode_index": len(self.episode_index),
        }
        if self.rewards is not None:
            lengths["rewards"] = len(self.rewards)
        if self.successes is not None:
            lengths["successes"] = len(self.successes)
        if self.action_executed is not None:
            lengths["action_executed"] = len(self.action_executed)
        if len(set(lengths.values())) != 1:
            raise DemosError(f"all arrays need the same number of transitions, got {lengths}")
        if self.next_observations.shape[1] != self.observations.shape[1]:
            raise DemosError(
                f"next_observations have dim {self.next_observations.shape[1]} but "
                f"observations have dim {self.observations.shape[1]}"
            )
        boundaries = np.count_nonzero(np.diff(self.episode_index)) + 1
        if boundaries != len(np.unique(self.episode_index)):
            # Interleaved episodes (e.g. collected from a VecEnv): group each episode's rows,
            # keeping their time order.
            order = np.argsort(self.episode_index, kind="stable")
            for name in _ARRAY_FIELDS:
                if getattr(self, name) is not None:
                    setattr(self, name, getattr(self, name)[order])

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(
        cls,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray,
        episode_index: np.ndarray | None = None,
        rewards: np.ndarray | None = None,
        successes: np.ndarray | None = None,
        action_executed: np.ndarray | None = None,
        env_id: str | None = None,
    ) -> Demos:
        """Build from transition arrays; without ``episode_index`` all rows are one episode."""
        if episode_index is None:
            episode_index = np.zeros(len(_as_float_matrix("observations", observations)), np.int64)
        return cls(
            observations,
            actions,
            next_observations,
            episode_index,
            rewards,
            successes,
            action_executed,
            env_id,
        )

    @classmethod
    def from_episodes(cls, episodes: Iterable[Mapping[str, Any]]) -> Demos:
        """Build from a list of episodes, each a dict with ``observations`` and ``actions``.

        Two layouts are accepted per episode:
        - ``len(observations) == len(actions) + 1`` (imitation, Minari): every action has a
          next state;
        - ``len(observations) == len(actions)`` (CCIL pickles): the last step has no next
          state and is dropped.
        Optional ``rewards`` and ``successes`` entries (one per action) are kept.
        """
        if isinstance(episodes, Mapping | str | bytes) or not isinstance(episodes, Iterable):
            raise DemosError(
                f"episodes must be an iterable of dicts, got {type(episodes).__name__}"
            )
        index_parts: list[np.ndarray]
        reward_parts: list[np.ndarray]
        success_parts: list[np.ndarray]
        obs_parts, act_parts, next_parts, index_parts, reward_parts = [], [], [], [], []
        success_parts = []
        has_rewards = None
        has_successes = None
        for number, episode in enumerate(episodes):
            if (
                not isinstance(episode, Mapping)
                or "observations" not in episode
                or "actions" not in episode
            ):
                raise DemosError(
                    f"episode {number} must be a dict with 'observations' and 'actions'"
                )
            obs = _as_float_matrix(f"episode {number} observations", episode["observations"])
            act = _as_actions(f"episode {number} actions", episode["actions"])
            if len(obs) == len(act) + 1:
                n_steps = len(act)
            elif len(obs) == len(act):
                n_steps = len(act) - 1
            else:
                raise DemosError(
                    f"episode {number} has {len(obs)} observations and {len(act)} actions; "
                    "expected len(observations) == len(actions) + 1 or equal lengths"
                )
            if n_steps < 1:
                raise DemosError(f"episode {number} has no complete transition")
            episode_rewards = episode.get("rewards", episode.get("rews"))
            if has_rewards is None:
                has_rewards = episode_rewards is not None
            elif has_rewards != (episode_rewards is not None):
                raise DemosError("either every episode or no episode must have rewards")
            episode_successes = episode.get("successes")
            if has_successes is None:
                has_successes = episode_successes is not None
            elif has_successes != (episode_successes is not None):
                raise DemosError("either every episode or no episode must have successes")
            obs_parts.append(obs[:n_steps])
            act_parts.append(act[:n_steps])
            next_parts.append(obs[1 : n_steps + 1])
            index_parts.append(np.full(n_steps, len(index_parts), dtype=np.int64))
            for parts, what, values, kind in (
                (reward_parts, "rewards", episode_rewards, "float"),
                (success_parts, "successes", episode_successes, "bool"),
            ):
                if values is not None:
                    array = _as_vector(f"episode {number} {what}", values, kind)
                    if len(array) not in (n_steps, len(act)):
                        raise DemosError(
                            f"episode {number} has {len(array)} {what} for {n_steps} transitions"
                        )
                    parts.append(array[:n_steps])
        if not obs_parts:
            raise DemosError("demos are empty: no episodes given")
        dims = {part.shape[1] for part in obs_parts}
        act_dims = {part.shape[1:] for part in act_parts}
        if len(dims) != 1 or len(act_dims) != 1:
            raise DemosError(f"episodes disagree on dims: observations {dims}, actions {act_dims}")
        return cls(
            np.concatenate(obs_parts),
            np.concatenate(act_parts),
            np.concatenate(next_parts),
            np.concatenate(index_parts),
            np.concatenate(reward_parts) if reward_parts else None,
            np.concatenate(success_parts) if success_parts else None,
        )

    @classmethod
    def from_imitation(cls, data: Any) -> Demos:
        """Build from any form of demonstrations imitation's ``BC`` takes (duck typed: imitation
        need not be installed).

        - a sequence or iterable of ``Trajectory`` / ``TrajectoryWithRew``: ``obs`` (T+1, dim)
          and ``acts`` (T, dim), one episode each;
        - ``Transitions``: ``obs``, ``acts``, ``next_obs`` and ``dones``; an episode ends after
          each ``done`` and wherever ``obs[i + 1] != next_obs[i]`` (a trajectory that was cut,
          e.g. ``terminal=False``, stays its own episode);
        - a torch ``DataLoader`` over ``Transitions``: its whole dataset (the loader's batch
          size and shuffling do not apply);
        - an iterable of dict batches with ``obs``, ``acts`` and ``next_obs`` (optional
          ``dones``, ``infos``, ``rews``), read once and concatenated, then split as
          ``Transitions``.

        Per-step ``infos`` carrying :data:`EXECUTED_ACTION_KEY` set ``action_executed``;
        rewards (``rews``) are kept. :class:`~sb3_decil.errors.DemosError` for
        ``TransitionsMinimal`` (no ``next_obs``), empty data and anything else.
        """
        if _is_transitions(data):
            return cls._from_transitions(
                data.obs,
                data.acts,
                data.next_obs,
                data.dones,
                getattr(data, "rews", None),
                getattr(data, "infos", None),
            )
        dataset = getattr(data, "dataset", None)  # a DataLoader's
        if _is_transitions(dataset):
            return cls.from_imitation(dataset)
        if any(hasattr(x, "acts") and not hasattr(x, "terminal") for x in (data, dataset)):
            raise DemosError(
                "TransitionsMinimal have no next_obs, which sb3_decil policies learn from: "
                "give Transitions (e.g. rollout.flatten_trajectories) or Trajectories"
                + (", or a DataLoader over them" if dataset is not None else "")
            )
        if isinstance(data, Iterable) and not isinstance(data, str | bytes | Mapping):
            items = list(data)
            if not items:
                raise DemosError("demonstrations are empty")
            if _is_trajectory(items[0]):
                return cls._from_trajectories(items)
            if isinstance(items[0], Mapping):
                return cls._from_batches(items)
        raise DemosError(
            "expected imitation Transitions (obs, acts, next_obs, dones), a sequence of "
            "Trajectory objects (obs, acts), a DataLoader over Transitions or dict batches "
            "(obs, acts, next_obs), got "
            f"{type(data).__name__}"
            + (": pass a list of Trajectories" if _is_trajectory(data) else "")
        )

    @classmethod
    def _from_transitions(
        cls, obs: Any, acts: Any, next_obs: Any, dones: Any, rews: Any, infos: Any
    ) -> Demos:
        obs = _as_float_matrix("obs", obs)
        next_obs = _as_float_matrix("next_obs", next_obs)
        dones = np.asarray(dones, dtype=bool).reshape(-1)
        if not len(obs) == len(next_obs) == len(dones):
            raise DemosError(
                f"Transitions have {len(obs)} obs, {len(next_obs)} next_obs and {len(dones)} dones"
            )
        ends = dones[:-1] | np.any(obs[1:] != next_obs[:-1], axis=1)
        episode_index = np.concatenate([[0], np.cumsum(ends)]).astype(np.int64)
        return cls(
            obs, acts, next_obs, episode_index, rews, action_executed=_executed_flags(infos, acts)
        )

    @classmethod
    def _from_trajectories(cls, trajectories: list[Any]) -> Demos:
        for number, trajectory in enumerate(trajectories):
            if not _is_trajectory(trajectory):
                raise DemosError(
                    f"item {number} is a {type(trajectory).__name__}, not a Trajectory"
                )
        demos = cls.from_episodes(
            {"observations": t.obs, "actions": t.acts, "rewards": getattr(t, "rews", None)}
            for t in trajectories
        )
        flags = [_executed_flags(getattr(t, "infos", None), t.acts) for t in trajectories]
        if all(f is None for f in flags):
            return demos
        executed = [
            np.ones(len(t.acts), bool) if f is None else f
            for f, t in zip(flags, trajectories, strict=True)
        ]
        return cls.from_arrays(
            demos.observations,
            demos.actions,
            demos.next_observations,
            demos.episode_index,
            demos.rewards,
            action_executed=np.concatenate(executed),
        )

    @classmethod
    def _from_batches(cls, batches: list[Any]) -> Demos:
        """Dict batches (``obs``, ``acts``, ``next_obs``; optional ``dones``, ``infos``,
        ``rews``: what imitation's data loaders yield) as one run of Transitions."""
        parts: dict[str, list[Any]] = {key: [] for key in ("obs", "acts", "next_obs", "dones")}
        rewards: list[Any] = []
        infos: list[Any] = []
        for number, batch in enumerate(batches):
            if not isinstance(batch, Mapping):
                raise DemosError(f"batch {number} is a {type(batch).__name__}, not a dict")
            missing = [key for key in ("obs", "acts", "next_obs") if key not in batch]
            if missing:
                raise DemosError(
                    f"batch {number} has no {missing}: sb3_decil policies learn from (obs, acts, "
                    "next_obs), so give Transitions or Trajectories rather than TransitionsMinimal"
                )
            n = len(batch["obs"])
            for key in ("obs", "acts", "next_obs"):
                parts[key].append(np.asarray(batch[key]))
            parts["dones"].append(np.asarray(batch.get("dones", np.zeros(n)), dtype=bool))
            rewards.append(batch.get("rews"))
            infos.extend([{}] * n if batch.get("infos") is None else list(batch["infos"]))
        obs, acts, next_obs, dones = (
            np.concatenate(parts[key]) for key in ("obs", "acts", "next_obs", "dones")
        )
        return cls._from_transitions(
            obs,
            acts,
            next_obs,
            dones,
            None if any(r is None for r in rewards) else np.concatenate(rewards),
            infos,
        )

    @classmethod
    def from_minari(cls, dataset: Any) -> Demos:
        """Build from a Minari dataset (a ``MinariDataset`` or the id of a local one), one
        episode per Minari episode; needs the ``[minari]`` extra. See
        :func:`sb3_decil.integrations.minari.minari_episodes`."""
        from sb3_decil.integrations.minari import minari_episodes

        return cls.from_episodes(minari_episodes(dataset))

    @classmethod
    def collect(
        cls,
        env: Any,
        expert: ExpertLike,
        n_episodes: int,
        seed: int | None = None,
    ) -> Demos:
        """Roll out ``expert`` in a Gymnasium ``env`` (or a Gymnasium id, made and closed here)
        for ``n_episodes`` (an int >= 1).

        ``expert``: an SB3 algorithm (a trained ``PPO``, ``SAC``, ...) or SB3 policy (its
        deterministic ``predict``), an sb3_decil policy or scripted expert, or a callable
        obs -> action. Box and Discrete action spaces are supported (discrete actions are kept
        as (N,) int64). Episode ``i`` is reset with seed ``seed + i`` (an int >= 0, or None);
        an expert with a ``seed`` method is seeded with ``seed`` first, so the same seed gives
        the same demos. DemosError for a bad ``n_episodes`` or ``seed``, TypeError for an SB3
        VecEnv (pass one env) or an env without ``reset`` and ``step``. The demos record the
        env's registered id (``env.spec.id``) as ``env_id``, and ``successes`` when the env
        reports ``info["success"]``.
        """
        check_collection(n_episodes, seed)
        check_single_env(env)
        if isinstance(env, str):
            import gymnasium as gym

            with contextlib.closing(gym.make(env)) as made:
                return cls.collect(made, expert, n_episodes, seed)
        if not (callable(getattr(env, "reset", None)) and callable(getattr(env, "step", None))):
            raise TypeError(f"env must be a Gymnasium env or id, got {type(env).__name__}")
        seed_expert(expert, seed)
        episodes = [
            rollout_episode(env, expert, seed=None if seed is None else seed + i)
            for i in range(n_episodes)
        ]
        return cls.from_episodes(with_success_flags(episodes)).with_env_id(recorded_env_id(env))

    def with_env_id(self, env_id: str | None) -> Demos:
        """These demos (the same arrays, not copied) recording ``env_id``; DemosError for an
        id in ``module:Id`` form."""
        return Demos(**{name: getattr(self, name) for name in _ARRAY_FIELDS}, env_id=env_id)

    # ------------------------------------------------------------------ properties
    @property
    def n_episodes(self) -> int:
        """Number of distinct episodes."""
        return len(np.unique(self.episode_index))

    @property
    def obs_dim(self) -> int:
        """Observation size (the second dim of ``observations``)."""
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        """Action size (the second dim of ``actions``; 1 for discrete actions)."""
        return 1 if self.discrete_actions else self.actions.shape[1]

    @property
    def discrete_actions(self) -> bool:
        """Whether the actions are discrete ((N,) int64) rather than continuous vectors."""
        return self.actions.ndim == 1

    def states(self) -> np.ndarray:
        """(N + n_episodes, obs_dim) every visited state once: all x_t plus each episode's last x_{t+1}."""
        last = np.append(self.episode_index[1:] != self.episode_index[:-1], True)
        return np.concatenate([self.observations, self.next_observations[last]])

    def episode_returns(self) -> np.ndarray:
        """(n_episodes,) sum of rewards per episode; raises if rewards are unknown."""
        if self.rewards is None:
            raise DemosError("these demos carry no rewards")
        _, inverse = np.unique(self.episode_index, return_inverse=True)
        return np.bincount(inverse, weights=self.rewards).astype(np.float64)

    def __len__(self) -> int:
        return len(self.observations)

    def __repr__(self) -> str:
        actions = "discrete actions" if self.discrete_actions else f"act_dim={self.act_dim}"
        env = "" if self.env_id is None else f", env_id={self.env_id!r}"
        return (
            f"Demos(n_episodes={self.n_episodes}, n_transitions={len(self)}, "
            f"obs_dim={self.obs_dim}, {actions}{env})"
        )

    # ------------------------------------------------------------------ operations
    def select_episodes(self, episodes: Sequence[int] | np.ndarray) -> Demos:
        """Return the demos of the given episode ids (a non-empty 1-D sequence of ints),
        renumbered 0..k-1 in the given order; an id given twice is copied as two episodes (a
        bootstrap sample). DemosError for anything else, a boolean mask included."""
        given = np.asarray(episodes)
        if given.size == 0:
            raise DemosError("episodes is empty: select at least one episode")
        if given.dtype == bool or not np.issubdtype(given.dtype, np.integer) or given.ndim != 1:
            raise DemosError(
                "episodes must be a 1-D sequence of int episode ids (for a boolean mask: "
                f"np.flatnonzero(mask)), got {given.dtype} of shape {given.shape}"
            )
        unknown = np.setdiff1d(given, self.episode_index)
        if len(unknown):
            ids = np.unique(self.episode_index)
            known = ", ".join(map(str, ids[:10].tolist())) + (", ..." if len(ids) > 10 else "")
            raise DemosError(f"unknown episode ids {unknown.tolist()} (these demos have {known})")
        parts = [np.flatnonzero(self.episode_index == e) for e in given]
        rows = np.concatenate(parts)
        new_index = np.concatenate(
            [np.full(len(part), i, np.int64) for i, part in enumerate(parts)]
        )
        return Demos(
            self.observations[rows],
            self.actions[rows],
            self.next_observations[rows],
            new_index,
            None if self.rewards is None else self.rewards[rows],
            None if self.successes is None else self.successes[rows],
            None if self.action_executed is None else self.action_executed[rows],
            self.env_id,
        )

    def split(self, val_episodes: int, seed: int | None = None) -> tuple[Demos, Demos]:
        """Split by episode into (train, validation); validation gets ``val_episodes`` episodes.

        Without a seed the last episodes go to validation; with one they are drawn at random.
        """
        ids = np.unique(self.episode_index)
        if not is_int(val_episodes):
            raise DemosError(f"val_episodes must be an int, got {val_episodes!r}")
        if len(ids) < 2:
            raise DemosError(
                f"split needs at least 2 episodes (one to train on, one to validate), these "
                f"demos have {len(ids)}"
            )
        if not 1 <= val_episodes < len(ids):
            raise DemosError(
                f"val_episodes must be between 1 and {len(ids) - 1} for {len(ids)} episodes, "
                f"got {val_episodes}"
            )
        if seed is not None:
            ids = np.random.default_rng(seed).permutation(ids)
        return self.select_episodes(ids[:-val_episodes]), self.select_episodes(ids[-val_episodes:])

    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Raise :class:`~sb3_decil.errors.SpaceMismatchError` if the dims do not match flat Box
        spaces, or the actions are not those of a Discrete action space (integers in its
        range)."""
        self._check_action_kind(action_space)
        checks = [("observation", self.obs_dim, observation_space)]
        if not self.discrete_actions:
            checks.append(("action", self.act_dim, action_space))
        for what, dim, space in checks:
            expected = int(np.prod(space.shape)) if space.shape else None
            if expected != dim:
                raise SpaceMismatchError(
                    f"demos have {what} dim {dim} but the {what} space is {space} (dim {expected})"
                )

    def _check_action_kind(self, action_space: spaces.Space) -> None:
        """SpaceMismatchError unless discrete demos meet a Discrete space (values in range)
        and continuous ones any other space."""
        if isinstance(action_space, spaces.Discrete):
            if not self.discrete_actions:
                raise SpaceMismatchError(
                    f"demos have continuous actions of shape {self.actions.shape} but the action "
                    f"space is {action_space}: discrete demos hold one integer action per "
                    "transition, (N,) int64 (collect them in the Discrete env, or pass "
                    "actions=array.astype(np.int64) of shape (N,))"
                )
            low, high = int(action_space.start), int(action_space.start + action_space.n - 1)
            outside = (self.actions < low) | (self.actions > high)
            if outside.any():
                row = int(np.argmax(outside))
                raise SpaceMismatchError(
                    f"demos have action {int(self.actions[row])} (row {row}), outside the action "
                    f"space {action_space} (actions {low}..{high})"
                )
        elif self.discrete_actions:
            raise SpaceMismatchError(
                f"demos have discrete actions ((N,) integers) but the action space is "
                f"{action_space}: for a continuous space pass float actions of shape (N, "
                "act_dim), e.g. actions.astype(np.float32)[:, None]"
            )

    # ------------------------------------------------------------------ persistence
    def checked(self) -> Demos:
        """These demos checked again as the constructor checks them (their arrays may have
        been changed since): a new Demos, or DemosError. ``save`` and every
        ``learn_from_demos`` call it."""
        return Demos(**{name: getattr(self, name) for name in _ARRAY_FIELDS}, env_id=self.env_id)

    def save(self, path: str | os.PathLike) -> None:
        """Write an ``.npz`` file atomically (a crash never leaves a half-written file); demos
        that no longer pass the constructor's checks raise DemosError and write nothing. The
        ``env_id``, when known, is the member ``env_id`` (a 0-d string array)."""
        checked = self.checked()
        arrays = {
            name: getattr(checked, name)
            for name in _ARRAY_FIELDS
            if getattr(checked, name) is not None
        }
        if checked.env_id is not None:
            arrays[ENV_ID_KEY] = np.array(checked.env_id)
        atomic_write(path, lambda handle: np.savez(handle, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Demos:
        """Read a file written by :meth:`save` (or ``np.savez_compressed``); no pickle is
        executed. The file is opened once, and only a regular file is opened (a FIFO, device
        or socket is refused first); before any array is allocated, every member's ``.npy``
        header is checked and the declared arrays must fit what the archive holds, within
        :data:`MAX_EXPANSION` (``_check_members``). Files without an ``env_id`` (written
        before it was recorded) load with None; one in ``module:Id`` form, or not a string, is a
        DemosError, as is every other defect."""
        path = as_path(path)
        try:
            handle = open_regular_file(path)
        except UnreadableFileError as error:
            raise _unreadable(path, error.reason) from None
        with handle:
            head = handle.read(9)
            handle.seek(0)
            if not head.startswith(b"PK"):
                raise _unreadable(
                    path,
                    "not an .npz archive, or a truncated one"
                    + (
                        "; it looks like a policy checkpoint (read those with load_policy)"
                        if starts_like_safetensors(head)
                        else ""
                    ),
                )
            try:
                _check_members(handle, path)
                handle.seek(0)
                with np.load(handle, allow_pickle=False) as data:
                    missing = [n for n in _ARRAY_FIELDS[:4] if n not in data.files]
                    if missing:
                        raise DemosError(
                            f"{path} is not an sb3_decil demos file: missing {missing}"
                        )
                    return cls(
                        **{n: data[n] for n in _ARRAY_FIELDS if n in data.files},
                        env_id=_stored_env_id(data, path),
                    )
            except DemosError:
                raise
            except READ_ERRORS as error:
                text = short_repr(str(error) or type(error).__name__, 200)
                raise _unreadable(path, text) from error


READ_ERRORS = (
    OSError,
    ValueError,
    TypeError,
    EOFError,
    MemoryError,
    zipfile.BadZipFile,
    zlib.error,
    lzma.LZMAError,
    NotImplementedError,
    RuntimeError,
)
"""What reading a damaged archive may raise (corrupt deflate streams, bad CRCs, lying
headers): each becomes a DemosError."""


def _stored_env_id(data: Any, path: Any) -> str | None:
    """The ``env_id`` member of an opened demos archive (None when absent)."""
    if ENV_ID_KEY not in data.files:
        return None
    stored = data[ENV_ID_KEY]
    if stored.shape != () or stored.dtype.kind != "U":
        raise DemosError(
            f"{path}: member {ENV_ID_KEY!r} must be a string, got {stored.dtype} of shape "
            f"{stored.shape}"
        )
    env_id = str(stored)
    if (problem := env_id_problem(env_id)) is not None:
        raise DemosError(f"{path} records an env id that is refused: {problem}")
    return env_id


MAX_EXPANSION = 20
"""The arrays of a demos archive may declare at most this many times the file's size, plus
:data:`EXPANSION_MARGIN` (``Demos.save`` stores them uncompressed: 1 time; deflated float
data rarely shrinks 3 times), so loading costs memory in proportion to the file."""
EXPANSION_MARGIN = 64 * 2**20
"""Bytes the arrays of a demos archive may declare beyond :data:`MAX_EXPANSION` times the file's
size (64 MiB)."""
MAX_MEMBERS = 64
"""Most members a demos archive may hold (``save`` writes at most 8)."""
COMPRESSIONS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}
"""The member compressions read (what ``np.savez`` and ``np.savez_compressed`` write)."""
MEMBER_DTYPE_KINDS = "biufU"
"""The ``.npy`` dtypes read: bools, integers, floats and (for ``env_id``) strings."""


def _unreadable(path: Path, reason: str) -> DemosError:
    return DemosError(f"could not read demos from {path}: {reason}")


def _check_members(handle: IO[bytes], path: Path) -> None:
    """DemosError, before any array is allocated, unless every member of the archive is a
    stored or deflated, unencrypted ``.npy`` whose header declares a plain dtype and a shape
    of non-negative ints, each array no larger than its member and all together within
    :data:`MAX_EXPANSION` of the file's size (a lying header, or a zip bomb)."""
    file_size = os.fstat(handle.fileno()).st_size
    with zipfile.ZipFile(handle) as archive:
        members = archive.infolist()
        if len(members) > MAX_MEMBERS:
            raise _unreadable(path, f"it holds {len(members)} members (at most {MAX_MEMBERS})")
        declared_total = 0
        for member in members:
            name = short_repr(member.filename)
            if member.flag_bits & 0x1:
                raise _unreadable(path, f"member {name} is encrypted")
            if member.compress_type not in COMPRESSIONS:
                raise _unreadable(
                    path,
                    f"member {name} uses zip compression method {member.compress_type}; "
                    "demos archives are stored or deflated (np.savez, np.savez_compressed)",
                )
            declared_total += member.file_size
            if declared_total > MAX_EXPANSION * file_size + EXPANSION_MARGIN:
                raise _unreadable(
                    path,
                    f"its members expand to more than {MAX_EXPANSION} times the "
                    f"file's {file_size} bytes",
                )
            with archive.open(member) as stream:
                shape, dtype = _npy_header(stream, path, name)
            declared = math.prod(shape) * dtype.itemsize
            if declared > member.file_size:
                raise _unreadable(
                    path,
                    f"{name} declares shape {shape} ({declared} bytes) but holds "
                    f"{member.file_size} bytes",
                )


def _npy_header(stream: IO[bytes], path: Path, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of the ``.npy`` header at the start of ``stream``; DemosError for a
    version, dtype or shape a demos file never holds."""
    version = np.lib.format.read_magic(stream)
    if version not in ((1, 0), (2, 0), (3, 0)):
        raise _unreadable(path, f"{name} is .npy format version {version}")
    read_header = (
        np.lib.format.read_array_header_1_0
        if version == (1, 0)
        else np.lib.format.read_array_header_2_0
    )
    shape, _, dtype = read_header(stream)
    if not all(type(n) is int and n >= 0 for n in shape) or len(shape) > 8:
        raise _unreadable(path, f"{name} declares the shape {short_repr(shape)}")
    if dtype.kind not in MEMBER_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype:
        raise _unreadable(path, f"{name} holds dtype {dtype}, not numbers or a string")
    return shape, dtype


def _executed_flags(infos: Any, actions: Any) -> np.ndarray | None:
    """(N,) bool: whether each step's info records an executed action equal to the labelled
    one (True where no info records one); None when no info does."""
    if infos is None:
        return None
    infos = list(infos)
    recorded = [isinstance(i, Mapping) and EXECUTED_ACTION_KEY in i for i in infos]
    if not any(recorded):
        return None
    labels = _as_float_matrix("acts", actions)
    if len(infos) != len(labels):
        raise DemosError(f"got {len(infos)} infos for {len(labels)} actions")
    flags = np.ones(len(labels), dtype=bool)
    for row, (info, has) in enumerate(zip(infos, recorded, strict=True)):
        if has:
            executed = np.asarray(info[EXECUTED_ACTION_KEY], dtype=np.float32).reshape(-1)
            flags[row] = executed.shape == labels[row].shape and np.allclose(
                executed, labels[row], rtol=1e-6, atol=1e-6
            )
    return flags


def _is_transitions(data: Any) -> bool:
    """Whether ``data`` looks like imitation's ``Transitions`` (obs, acts, next_obs, dones)."""
    return all(hasattr(data, name) for name in ("obs", "acts", "next_obs", "dones"))


def _is_trajectory(data: Any) -> bool:
    """Whether ``data`` looks like imitation's ``Trajectory`` (obs, acts, no next_obs)."""
    return hasattr(data, "obs") and hasattr(data, "acts") and not hasattr(data, "next_obs")


def as_demos(data: Any) -> Demos:
    """``data`` as :class:`Demos`: Demos checked again (:meth:`Demos.checked`); imitation's
    Trajectory sequences and Transitions through :meth:`Demos.from_imitation`;
    :class:`~sb3_decil.errors.DemosError` for an empty sequence or bad data, ``TypeError`` for
    anything else."""
    if isinstance(data, Demos):
        return data.checked()
    if isinstance(data, Sequence) and not isinstance(data, str) and len(data) == 0:
        raise DemosError(f"demos are empty: got an empty {type(data).__name__}")
    if _is_transitions(data) or (
        isinstance(data, Sequence) and len(data) > 0 and all(_is_trajectory(t) for t in data)
    ):
        return Demos.from_imitation(data)
    raise TypeError(
        "demos must be a sb3_decil.Demos, a sequence of imitation Trajectory objects or "
        f"imitation Transitions (for episode dicts use Demos.from_episodes), got "
        f"{type(data).__name__}"
    )
