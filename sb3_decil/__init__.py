"""sb3_decil: DeCIL and imitation-learning baselines as Stable-Baselines3 policies.

Importing the package registers its Gymnasium environments (``sb3_decil/Intersection-v0`` and
``sb3_decil/MetaWorld-<task>``; see :mod:`sb3_decil.envs`).
"""

from sb3_decil.algorithms import DART, MOReL
from sb3_decil.contraction import SensitivityRatio, decil_sensitivity_ratio, sensitivity_ratio
from sb3_decil.data import Demos, TransitionBatch, collect_demos
from sb3_decil.envs import IntersectionExpert, make_expert, register_envs
from sb3_decil.errors import (
    CheckpointError,
    DemoCollectionError,
    DemosError,
    HyperparameterError,
    SpaceMismatchError,
)
from sb3_decil.policies import (
    BC,
    DeCIL,
    DiffusionPolicy,
    Hyperparameters,
    ImitationPolicy,
    JointBC,
    NoisyBC,
    RecurrentBC,
    StableBC,
    load_policy,
)
from sb3_decil.selection import Selection, select_by_heldout_error
from sb3_decil.version import __version__

register_envs()

__all__ = [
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
