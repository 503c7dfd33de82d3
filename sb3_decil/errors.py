"""Exceptions raised by sb3_decil (the input errors subclass ``ValueError``, so callers can
catch them broadly) and :func:`is_int`, the check behind the count and seed errors."""

from __future__ import annotations

import numbers
from typing import Any


def is_int(value: Any) -> bool:
    """Whether ``value`` is an integer (Python or NumPy), not a bool: the test behind every
    count and seed argument's error."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


class DemosError(ValueError):
    """Demonstrations are empty, malformed, non-finite or do not match the spaces."""


class CheckpointError(ValueError):
    """A file is not an sb3_decil checkpoint, is corrupt, or has an unsupported format version."""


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
    """Training produced a non-finite loss; the policy keeps the weights of the last finite epoch."""


class UsageError(ValueError):
    """A command-line argument is wrong (the CLI prints it on one line and exits with 2)."""


def missing_extra(what: str, extra: str, requirement: str) -> str:
    """The message for an optional dependency that is not installed: ``what`` comes with the
    package's ``extra`` (installed from a clone; sb3-decil is not on PyPI) or as ``requirement``."""
    return (
        f'{what} is not installed; install it with pip install -e ".[{extra}]" in a clone of '
        f'sb3-decil, or on its own: pip install "{requirement}"'
    )
