"""``ScriptedExpert``: the base of the scripted demonstrators that ship with the envs.

An expert is both a plain callable obs -> action and an SB3-style policy (``predict``,
``observation_space``, ``action_space``), so ``Demos.collect``, ``evaluate``,
``evaluate_under_noise``, SB3's ``evaluate_policy`` and imitation's rollouts all take it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from gymnasium import spaces


class ScriptedExpert(ABC):
    """A scripted expert over 1-D Box spaces; subclasses implement :meth:`act` on a batch."""

    observation_space: spaces.Box
    action_space: spaces.Box

    @abstractmethod
    def act(self, observations: np.ndarray) -> np.ndarray:
        """float64 observations (B, obs_dim) -> float32 actions (B, act_dim)."""

    @property
    def obs_dim(self) -> int:
        """Observation size (what ``__call__`` checks): ``observation_space``'s."""
        return self.observation_space.shape[0]

    def __call__(self, obs: Any) -> np.ndarray:
        """obs (obs_dim,) -> action (act_dim,); obs (B, obs_dim) -> actions (B, act_dim)."""
        array = np.asarray(obs, dtype=np.float64)
        obs_dim = self.obs_dim
        if array.ndim not in (1, 2) or array.shape[-1] != obs_dim:
            raise ValueError(
                f"{type(self).__name__} expects observations of shape ({obs_dim},) or "
                f"(B, {obs_dim}), got shape {array.shape}"
            )
        actions = np.asarray(self.act(np.atleast_2d(array)), dtype=np.float32)
        return actions[0] if array.ndim == 1 else actions

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3-style ``predict``: ``(actions, None)``. A stochastic expert samples even with
        ``deterministic=True`` (its randomness is part of the demonstrator)."""
        return self(observation), None

    def seed(self, seed: int | None) -> None:  # noqa: B027  (a no-op is the right default)
        """Reseed the expert's own randomness (no-op for deterministic experts)."""
