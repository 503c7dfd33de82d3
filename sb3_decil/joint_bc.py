"""Joint BC: one network predicting the action and the next state (the paper's Fig. 3 ablation).

This is DeCIL's joint dynamics model used on its own, without a denoiser (spec 2.3).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from gymnasium import spaces

from sb3_decil.nn import SkipSumMLP
from sb3_decil.policy import ImitationPolicy
from sb3_decil.training import Batch


class JointBC(ImitationPolicy):
    """x_t -> [a_t, x_{t+1}] with one MLP; the action is the first ``act_dim`` outputs.

    Loss: ``w * MSE_action + (1 - w) * MSE_state``, each MSE a mean over its own dims, in
    normalized units.

    Args:
        observation_space, action_space: 1-D Box spaces.
        action_loss_weight: w. Default 0.72, the authors' ``ACTION_LOSS_WEIGHT_BC``.
        **kwargs: shared settings of :class:`sb3_decil.policy.ImitationPolicy`.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        action_loss_weight: float = 0.72,
        **kwargs: Any,
    ) -> None:
        if not 0.0 <= action_loss_weight <= 1.0:
            raise ValueError(f"action_loss_weight must be in [0, 1], got {action_loss_weight}")
        self.action_loss_weight = action_loss_weight
        super().__init__(observation_space, action_space, **kwargs)

    def _build(self) -> None:
        self.model = SkipSumMLP(
            self.obs_dim, self.act_dim + self.obs_dim, self.hidden_dim, self.n_layers
        )

    def compute_loss(
        self, batch: Batch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        out = self.model(batch["obs"])
        action_loss = F.mse_loss(out[:, : self.act_dim], batch["act"])
        state_loss = F.mse_loss(out[:, self.act_dim :], batch["next_obs"])
        w = self.action_loss_weight
        loss = w * action_loss + (1 - w) * state_loss
        return loss, {"loss": loss, "action_loss": action_loss, "state_loss": state_loss}

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs)[:, : self.act_dim]

    def _predict_next_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalized observations (B, obs_dim) -> predicted normalized next states."""
        return self.model(obs)[:, self.act_dim :]
