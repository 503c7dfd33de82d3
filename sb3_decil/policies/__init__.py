"""Every supervised imitation method as an SB3 ``BasePolicy``, one module per method.

Adding a method: one module with a subclass of
:class:`~sb3_decil.policies.base.ImitationPolicy` (and its ``Hyperparameters``), plus its export
line here; subclassing registers it for ``load_policy`` and the CLI.
"""

from sb3_decil.policies.base import POLICY_CLASSES, ImitationPolicy, load_policy, policy_class
from sb3_decil.policies.bc import BC
from sb3_decil.policies.decil import DeCIL
from sb3_decil.policies.diffusion import DiffusionPolicy
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter
from sb3_decil.policies.joint_bc import JointBC
from sb3_decil.policies.noisy_bc import NoisyBC
from sb3_decil.policies.recurrent_bc import RecurrentBC
from sb3_decil.policies.stable_bc import StableBC

__all__ = [
    "BC",
    "POLICY_CLASSES",
    "DeCIL",
    "DiffusionPolicy",
    "Hyperparameters",
    "ImitationPolicy",
    "JointBC",
    "NoisyBC",
    "RecurrentBC",
    "StableBC",
    "hyperparameter",
    "load_policy",
    "policy_class",
]
