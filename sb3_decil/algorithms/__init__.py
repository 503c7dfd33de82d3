"""Methods that are more than one supervised loss: each an algorithm object that trains the
networks of an sb3_decil policy, the policy being what users construct, train, ``predict``
with and save.

- :class:`~sb3_decil.algorithms.dart.DART` (:mod:`.dart`): an interactive expert rolled out
  with optimized action noise, any supervised policy retrained on the aggregated labels (the
  algorithm: :class:`~sb3_decil.algorithms.dart.DARTRun`);
- :class:`~sb3_decil.algorithms.morel.MOReL` (:mod:`.morel`): offline model-based RL, an SB3
  PPO policy trained in a pessimistic MDP built from an ensemble of learned dynamics models
  (the algorithm: :class:`~sb3_decil.algorithms.morel.MOReLRun`).

Importing this package registers both policy classes for ``load_policy`` and the CLI.
"""

from sb3_decil.algorithms.dart import DART, DARTHyperparameters, DARTRun
from sb3_decil.algorithms.morel import (
    EnsembleMLP,
    MOReL,
    MOReLHyperparameters,
    MOReLRun,
    PessimisticMDP,
)
from sb3_decil.rewards import REWARD_FUNCTIONS

__all__ = [
    "DART",
    "REWARD_FUNCTIONS",
    "DARTHyperparameters",
    "DARTRun",
    "EnsembleMLP",
    "MOReL",
    "MOReLHyperparameters",
    "MOReLRun",
    "PessimisticMDP",
]
