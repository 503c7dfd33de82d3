"""Observation and action spaces as JSON, the checks that spaces agree, and the warning for an
env whose observations SB3's ``VecNormalize`` rescales (:func:`warn_if_vec_normalize`).

Box spaces of float32 / float64 (every sb3_decil policy's observations and continuous actions)
and Discrete spaces (the discrete actions of BC, NoisyBC and DeCIL) are described; infinite
bounds are written as JSON ``Infinity``. :func:`space_from_json` validates what it reads, since
the description may come from an untrusted file.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_decil.errors import CheckpointError, SpaceMismatchError, short_repr


def space_to_json(space: spaces.Space) -> dict[str, Any]:
    """Describe a Box space (bounds as lists; inf is written as JSON Infinity) or a Discrete
    space (``n`` and ``start``) as JSON."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if not isinstance(space, spaces.Box):
        raise SpaceMismatchError(f"only Box and Discrete spaces can be saved, got {space}")
    return {
        "type": "Box",
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        "low": space.low.astype(np.float64).reshape(-1).tolist(),
        "high": space.high.astype(np.float64).reshape(-1).tolist(),
    }


MAX_SPACE_SIZE = 1_000_000
"""Largest number of elements a stored space may declare."""
SPACE_DTYPES = ("float32", "float64")


def space_from_json(description: Any) -> spaces.Box | spaces.Discrete:
    """Inverse of :func:`space_to_json`; :class:`~sb3_decil.errors.CheckpointError` for anything
    that is not a float Box of at most :data:`MAX_SPACE_SIZE` elements with numeric bounds
    low <= high, or a Discrete space of 1 to :data:`MAX_SPACE_SIZE` actions."""
    if not isinstance(description, dict):
        raise CheckpointError(f"a space must be a JSON object, got {short_repr(description)}")
    if description.get("type") == "Discrete":
        return _discrete_from_json(description)
    if description.get("type") != "Box":
        kind = short_repr(description.get("type"))
        raise CheckpointError(f"unsupported space description {kind}")
    shape = description.get("shape")
    if (
        not isinstance(shape, list)
        or not 1 <= len(shape) <= 8
        or not all(type(n) is int and n >= 1 for n in shape)
        or math.prod(shape) > MAX_SPACE_SIZE
    ):
        raise CheckpointError(
            f"space shape must be a short list of positive ints, got {short_repr(shape)}"
        )
    if description.get("dtype") not in SPACE_DTYPES:
        raise CheckpointError(
            f"space dtype must be one of {SPACE_DTYPES}, got {short_repr(description.get('dtype'))}"
        )
    bounds = []
    for name in ("low", "high"):
        values = description.get(name)
        if (
            not isinstance(values, list)
            or len(values) != math.prod(shape)
            or not all(type(v) is float or (type(v) is int and abs(v) <= FLOAT_MAX) for v in values)
        ):
            raise CheckpointError(
                f"space {name} must be a list of {math.prod(shape)} numbers (within float "
                f"range), got {short_repr(values)}"
            )
        bounds.append(np.asarray(values, dtype=np.float64).reshape(shape))
    low, high = bounds
    dtype = np.dtype(description["dtype"])
    problem = box_bounds_problem(low, high, dtype)
    if problem is not None:
        raise CheckpointError(f"space has {problem}")
    return spaces.Box(
        low=low.astype(dtype), high=high.astype(dtype), shape=tuple(shape), dtype=dtype
    )


FLOAT_MAX = float(np.finfo(np.float64).max)


def box_bounds_problem(low: np.ndarray, high: np.ndarray, dtype: np.dtype) -> str | None:
    """What makes Box bounds ``low``, ``high`` (float64 arrays of one shape) unusable for a
    space of ``dtype``, or None: NaN, low > high, a bound infinite on the wrong side (low =
    +inf or high = -inf: every action clipped to inf), or a finite bound beyond ``dtype``'s
    range (it would become inf)."""
    largest = float(np.finfo(dtype).max)
    if np.isnan(low).any() or np.isnan(high).any():
        return "a NaN bound"
    if (low == np.inf).any() or (high == -np.inf).any():
        return "a low bound of +inf or a high bound of -inf"
    for bound in (low, high):
        finite = bound[np.isfinite(bound)]
        if finite.size and np.abs(finite).max() > largest:
            return f"a bound beyond {dtype}'s range (|x| > {largest:.3g})"
    if np.any(low > high):
        return "low > high in some dim"
    return None


def _discrete_from_json(description: dict[str, Any]) -> spaces.Discrete:
    n, start = description.get("n"), description.get("start", 0)
    if type(n) is not int or not 1 <= n <= MAX_SPACE_SIZE:
        raise CheckpointError(
            f"a Discrete space needs n, an int in [1, {MAX_SPACE_SIZE}], got {short_repr(n)}"
        )
    if type(start) is not int or abs(start) > 2**62:
        raise CheckpointError(f"a Discrete space's start must be an int, got {short_repr(start)}")
    return spaces.Discrete(n, start=start)


def spaces_equal(a: spaces.Space, b: spaces.Space) -> bool:
    """True when two Box spaces have the same shape and bounds (dtype float32/64 ignored), or
    two Discrete spaces the same ``n`` and ``start``."""
    if isinstance(a, spaces.Discrete) or isinstance(b, spaces.Discrete):
        return (
            isinstance(a, spaces.Discrete)
            and isinstance(b, spaces.Discrete)
            and (int(a.n), int(a.start)) == (int(b.n), int(b.start))
        )
    return (
        isinstance(a, spaces.Box)
        and isinstance(b, spaces.Box)
        and a.shape == b.shape
        and np.array_equal(a.low.astype(np.float64), b.low.astype(np.float64))
        and np.array_equal(a.high.astype(np.float64), b.high.astype(np.float64))
    )


def warn_if_vec_normalize(env: Any, stacklevel: int = 3) -> None:
    """Warn when ``env`` is (or wraps) SB3's ``VecNormalize``: sb3_decil policies normalize
    their own inputs with their demos' statistics (saved in the policy), so observations that
    VecNormalize has normalized again reach them in other units."""
    from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

    if isinstance(env, VecEnv) and unwrap_vec_normalize(env) is not None:
        warnings.warn(
            "the env is wrapped in VecNormalize, but sb3_decil policies normalize their own "
            "inputs (with the demos' statistics): give them the raw observations, e.g. "
            "venv.venv or norm_obs=False (unless the demos were collected through this "
            "VecNormalize with frozen statistics)",
            UserWarning,
            stacklevel=stacklevel,
        )


def warn_if_actions_beyond_bounds(actions: np.ndarray, action_space: spaces.Space) -> None:
    """Warn when Box ``actions`` (N, act_dim) go beyond ``action_space``'s bounds by more than
    1e-6 of their span: ``predict`` clips to the bounds, so a policy cannot reproduce them."""
    if not isinstance(action_space, spaces.Box) or actions.ndim != 2 or not len(actions):
        return
    low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
    if actions.shape[1] != len(low):
        return
    tolerance = 1e-6 * np.where(np.isfinite(high - low), high - low, 1.0)
    beyond = np.maximum(actions - high - tolerance, low - tolerance - actions).max(axis=0)
    if (beyond > 0).any():
        worst = int(np.argmax(beyond))
        warnings.warn(
            f"the demos' actions go beyond the action space's bounds (dim {worst}: from "
            f"{actions[:, worst].min():.4g} to {actions[:, worst].max():.4g}, bounds "
            f"[{low[worst]:.4g}, {high[worst]:.4g}]): predict clips its actions to the bounds, "
            "so the policy cannot reproduce these (demos of another env, or unscaled actions?)",
            UserWarning,
            stacklevel=5,  # the caller of learn_from_demos
        )


def check_spaces_match(
    observation_space: spaces.Space,
    action_space: spaces.Space,
    env_observation_space: spaces.Space,
    env_action_space: spaces.Space,
    what: str = "the environment",
) -> None:
    """Raise :class:`~sb3_decil.errors.SpaceMismatchError` naming the space that differs."""
    for name, ours, theirs in (
        ("observation", observation_space, env_observation_space),
        ("action", action_space, env_action_space),
    ):
        if not spaces_equal(ours, theirs):
            raise SpaceMismatchError(f"policy {name} space {ours} does not match {what}'s {theirs}")
