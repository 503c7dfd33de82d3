"""sb3_decil: DeCIL and imitation-learning baselines as Stable-Baselines3 policies.

Importing the package registers its Gymnasium environments (``sb3_decil/Intersection-v0``,
``sb3_decil/HighwayIntersection-v0`` and ``sb3_decil/MetaWorld-<task>``, also spelled
``metaworld/<task>``; see :mod:`sb3_decil.envs`). The policies, demos and the rest
of the names below load on first use (PEP 562), so that an install without torch and
Stable-Baselines3 can still run exported policies with :mod:`sb3_decil.deploy`; such an install
registers no environments.
"""

from __future__ import annotations

import typing

from sb3_decil.errors import (
    CheckpointError,
    DemoCollectionError,
    DemosError,
    HyperparameterError,
    SpaceMismatchError,
)
from sb3_decil.version import __version__

if typing.TYPE_CHECKING:  # what type checkers see for the names loaded on first use
    from sb3_decil._api import *  # noqa: F403

_TRAINING_DEPENDENCIES = ("torch", "stable_baselines3")
"""The base dependencies that everything but :mod:`sb3_decil.deploy` needs."""

__all__ = [  # noqa: F405 (the names of sb3_decil._api, on first use)
    "BC",
    "CheckpointError",
    "DART",
    "DeCIL",
    "DemoCollectionError",
    "Demos",
    "DemosError",
    "DiffusionPolicy",
    "Hyperparameters",
    "HyperparameterError",
    "ImitationPolicy",
    "IntersectionExpert",
    "JointBC",
    "MOReL",
    "NoisyBC",
    "RecurrentBC",
    "Selection",
    "SensitivityRatio",
    "SpaceMismatchError",
    "StableBC",
    "TransitionBatch",
    "__version__",
    "collect_demos",
    "decil_sensitivity_ratio",
    "load_policy",
    "select_by_heldout_error",
    "make_expert",
    "sensitivity_ratio",
]


def __getattr__(name: str) -> object:
    """A name of :mod:`sb3_decil._api`, imported (with every policy class) on first use."""
    if name not in __all__:
        raise AttributeError(f"module 'sb3_decil' has no attribute {name!r}")
    from sb3_decil import _api

    value = getattr(_api, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


def _register_envs() -> None:
    """Register the environments, unless torch or Stable-Baselines3 (which their scripted
    experts need) is not installed."""
    try:
        from sb3_decil.envs import register_envs
    except ModuleNotFoundError as error:
        if error.name not in _TRAINING_DEPENDENCIES:
            raise
        return
    register_envs()


_register_envs()
