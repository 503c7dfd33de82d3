"""sb3_decil: DeCIL and imitation-learning baselines as Stable-Baselines3 policies.

Importing the package registers its Gymnasium environments (``sb3_decil/Intersection-v0``).
"""

from sb3_decil.bc import BC
from sb3_decil.decil import DeCIL
from sb3_decil.demos import Demos
from sb3_decil.diffusion import DiffusionPolicy
from sb3_decil.envs import register_envs
from sb3_decil.errors import CheckpointError, DemosError, SpaceMismatchError
from sb3_decil.joint_bc import JointBC
from sb3_decil.noisy_bc import NoisyBC
from sb3_decil.policy import ImitationPolicy, load_policy
from sb3_decil.stable_bc import StableBC
from sb3_decil.version import __version__

register_envs()

__all__ = [
    "BC",
    "CheckpointError",
    "DeCIL",
    "Demos",
    "DemosError",
    "DiffusionPolicy",
    "ImitationPolicy",
    "JointBC",
    "NoisyBC",
    "SpaceMismatchError",
    "StableBC",
    "__version__",
    "load_policy",
]
