"""The names of ``sb3_decil`` that need torch and Stable-Baselines3: the package imports this
module on first use of one of them (``from sb3_decil import BC``), so that ``import sb3_decil``
and :mod:`sb3_decil.deploy` work without torch."""

from sb3_decil.algorithms import DART, MOReL
from sb3_decil.contraction import SensitivityRatio, decil_sensitivity_ratio, sensitivity_ratio
from sb3_decil.data import Demos, TransitionBatch, collect_demos
from sb3_decil.envs import IntersectionExpert, make_expert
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

__all__ = [
    "BC",
    "DART",
    "DeCIL",
    "Demos",
    "DiffusionPolicy",
    "Hyperparameters",
    "ImitationPolicy",
    "IntersectionExpert",
    "JointBC",
    "MOReL",
    "NoisyBC",
    "RecurrentBC",
    "Selection",
    "SensitivityRatio",
    "StableBC",
    "TransitionBatch",
    "collect_demos",
    "decil_sensitivity_ratio",
    "load_policy",
    "make_expert",
    "select_by_heldout_error",
    "sensitivity_ratio",
]
