"""Exceptions raised by sb3_decil (the input errors subclass ``ValueError``, so callers can
catch them broadly), :func:`is_int`, the check behind the count and seed errors, and
:func:`short_repr`, how error messages quote a value."""

from __future__ import annotations

import numbers
from typing import Any


def is_int(value: Any) -> bool:
    """Whether ``value`` is an integer (Python or NumPy), not a bool: the test behind every
    count and seed argument's error."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (``...`` marks a cut), so an error message
    quoting a value read from a file stays one short line; an int too long for ``repr`` (over
    4300 digits) is described by its size."""
    try:
        text = repr(value)
    except ValueError:  # int-to-string conversion limit
        return f"<an int of about {int(value.bit_length() * 0.30103)} digits>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


MAX_ENV_ID_LENGTH = 200
"""The most characters an env id recorded in a file may have."""


def env_id_problem(env_id: Any) -> str | None:
    """Why ``env_id`` cannot be an env id recorded in a file (demos, checkpoints), or None when
    it can: a non-empty string of at most :data:`MAX_ENV_ID_LENGTH` characters without ``:``
    (``gymnasium.make("module:Id")`` imports ``module``, which an id read from a file must
    never make it do)."""
    if not isinstance(env_id, str) or not 0 < len(env_id) <= MAX_ENV_ID_LENGTH:
        return f"an env id must be a string of 1 to {MAX_ENV_ID_LENGTH} characters, got {short_repr(env_id)}"
    if ":" in env_id:
        return (
            f"{short_repr(env_id)} is in gymnasium's module:Id form, which imports a module: "
            "record the registered id alone (the part after ':')"
        )
    return None


class DemosError(ValueError):
    """Demonstrations are empty, malformed, non-finite or do not match the spaces."""


class CheckpointError(ValueError):
    """A file is not an sb3_decil checkpoint, is corrupt, or has an unsupported format version."""


class ExportError(ValueError):
    """A policy cannot be exported to ONNX: its inference does not trace to a graph (the message
    says what failed)."""


class OnnxModelError(ValueError):
    """A file is not an ONNX model exported by sb3_decil: not ONNX, corrupt, without sb3_decil's
    metadata, of another format version, or with a graph that does not match its metadata."""


class SpaceMismatchError(ValueError):
    """Observation/action spaces of a policy, demos or environment do not agree."""


class HyperparameterError(ValueError, TypeError):
    """A policy hyperparameter has the wrong type, is not finite, is out of range or unknown."""


class DemoCollectionError(DemosError, RuntimeError):
    """An expert did not produce the requested (successful) episodes."""


class SaveError(OSError):
    """A file could not be written (read-only folder, target is a folder, disk full, ...); the
    message names the target, and any previous file there is intact."""


class TrainingDivergedError(RuntimeError):
    """Training produced a non-finite loss; the policy keeps the weights of the last epoch whose
    loss was finite (at the weights it ended with, too)."""


class MethodOutputError(TypeError):
    """A policy class's own hook returned what the shared code cannot use: a loss that is not
    (a scalar tensor, a dict of tensor parts with ``"loss"``), ``_act`` output that is not
    (B, act_dim), a scripted expert's ``act`` output that is not one action per observation. A
    bug in the method, named where it is first used."""


class UsageError(ValueError):
    """A command-line argument is wrong (the CLI prints it on one line and exits with 2)."""


class DeviceError(ValueError):
    """A device name is unknown, or a move asks for a device that this torch cannot reach
    (``policy.to("cuda")`` where CUDA is not available)."""


class EnvError(TypeError):
    """An env factory (``make_env``) returned something that is not a Gymnasium env."""


SEED_RANGE = 2**63 - 1
"""The largest seed (of training, evaluation and a policy's ``seed`` setting)."""


def checked_seed(seed: Any) -> int:
    """``seed`` as an int in [0, :data:`SEED_RANGE`] (NumPy ints accepted), else
    :class:`HyperparameterError`."""
    if not is_int(seed) or not 0 <= seed <= SEED_RANGE:
        raise HyperparameterError(
            f"seed must be an integer in [0, {SEED_RANGE}], got {type(seed).__name__} "
            f"{short_repr(seed)}"
        )
    return int(seed)


def missing_extra(what: str, extra: str, requirement: str) -> str:
    """The message for an optional dependency that is not installed: ``what`` comes with the
    package's ``extra`` (installed from a clone; sb3-decil is not on PyPI) or as ``requirement``."""
    return (
        f'{what} is not installed; install it with pip install -e ".[{extra}]" in a clone of '
        f'sb3-decil, or on its own: pip install "{requirement}"'
    )
