"""Reward functions known by name, as ``MOReL(reward=<name>)`` and its checkpoints name them.

An env registration declares its env's reward (:class:`sb3_decil.envs.EnvEntry`'s ``reward``,
a :class:`KnownReward`) and :func:`sb3_decil.envs.register_env` records it here, so the
algorithms that take a known reward look it up without importing any env module.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

RewardFunction = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(observations (B, obs_dim), actions (B, act_dim), next observations (B, obs_dim)) -> (B,)
rewards, all in raw units."""

LEARNED = "learned"
"""The reward setting of a reward model fit to the demos (not a name a known reward may take)."""

REWARD_FUNCTIONS: dict[str, RewardFunction] = {}
"""Every known reward function by name (filled by the env registrations)."""


@dataclass(frozen=True)
class KnownReward:
    """A reward function and the name it is known by (e.g. ``"intersection"``)."""

    name: str
    function: RewardFunction

    def __post_init__(self) -> None:
        if not self.name or self.name == LEARNED:
            raise ValueError(
                f"a known reward needs a name other than {LEARNED!r}, got {self.name!r}"
            )
        if not callable(self.function):
            raise TypeError(f"a known reward's function must be callable, got {self.function!r}")


def register_reward(reward: KnownReward) -> None:
    """Make ``reward.function`` known as ``reward.name`` (a name registered again is replaced)."""
    REWARD_FUNCTIONS[reward.name] = reward.function
