"""``ScriptedExpert``: the base of the scripted demonstrators that ship with the envs.

An expert is an SB3 ``BasePolicy`` without parameters (a torch module holding no weights) as
well as a plain callable obs -> action, so ``Demos.collect``, ``evaluate``,
``evaluate_under_noise``, SB3's ``evaluate_policy`` and imitation's rollouts and DAgger (which
call ``predict`` on ``BasePolicy`` instances) all take it as it is.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from sb3_decil.errors import MethodOutputError


class ScriptedExpert(BasePolicy):
    """A scripted expert over a 1-D Box observation space and a 1-D Box or Discrete action
    space; subclasses pass the spaces to ``__init__`` and implement :meth:`act` on a batch.
    ``predict`` and calls run on NumPy arrays."""

    observation_space: spaces.Box
    action_space: spaces.Box | spaces.Discrete

    def __init__(
        self, observation_space: spaces.Box, action_space: spaces.Box | spaces.Discrete
    ) -> None:
        super().__init__(observation_space, action_space)

    @abstractmethod
    def act(self, observations: np.ndarray) -> np.ndarray:
        """float64 observations (B, obs_dim) -> float32 actions (B, act_dim), or (B,) integer
        actions for a Discrete action space."""

    @property
    def obs_dim(self) -> int:
        """Observation size (what ``__call__`` checks): ``observation_space``'s."""
        return self.observation_space.shape[0]

    def __call__(self, obs: Any) -> np.ndarray:
        """obs (obs_dim,) -> action (act_dim,); obs (B, obs_dim) -> actions (B, act_dim);
        Discrete actions are int64 of shape () and (B,)."""
        array = np.asarray(obs, dtype=np.float64)
        obs_dim = self.obs_dim
        if array.ndim not in (1, 2) or array.shape[-1] != obs_dim:
            raise ValueError(
                f"{type(self).__name__} expects observations of shape ({obs_dim},) or "
                f"(B, {obs_dim}), got shape {array.shape}"
            )
        space = self.action_space
        discrete = isinstance(space, spaces.Discrete)
        batch = np.atleast_2d(array)
        actions = np.asarray(self.act(batch), dtype=np.int64 if discrete else np.float32)
        expected = (len(batch),) if discrete else (len(batch), *cast(spaces.Box, space).shape)
        if actions.shape != expected:
            raise MethodOutputError(
                f"{type(self).__name__}.act must return actions of shape {expected} for "
                f"{len(batch)} observations, got {actions.shape}"
            )
        return actions[0, ...] if array.ndim == 1 else actions

    def forward(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """Observations (B, obs_dim) as a tensor -> actions (B, act_dim) as a float32 tensor
        ((B,) int64 for a Discrete action space)."""
        return torch.as_tensor(self(obs.detach().cpu().numpy()))

    def _predict(
        self, observation: torch.Tensor | dict[str, torch.Tensor], deterministic: bool = False
    ) -> torch.Tensor:
        """SB3's hook behind ``BasePolicy.predict``; :meth:`predict` itself skips tensors."""
        assert isinstance(observation, torch.Tensor)  # a Box space
        return self.forward(observation)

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
