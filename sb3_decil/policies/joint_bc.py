"""Joint BC: one network predicting the action and the next state (the paper's Fig. 3 ablation).

This is DeCIL's joint dynamics model used on its own, without a denoiser.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.nn import SkipSumMLP
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter


@dataclass(frozen=True)
class JointBCHyperparameters(Hyperparameters):
    """The shared settings, plus:

    Attributes:
        action_loss_weight: w in ``w * MSE_action + (1 - w) * MSE_state``; default 0.72, the
            authors' ``ACTION_LOSS_WEIGHT_BC``.
    """

    action_loss_weight: float = hyperparameter(0.72, low=0.0, high=1.0)


class JointBC(ImitationPolicy):
    """x_t -> [a_t, x_{t+1}] with one MLP; the action is the first ``act_dim`` outputs.

    Loss: ``w * MSE_action + (1 - w) * MSE_state``, each MSE a mean over its own dims, in
    normalized units.
    """

    Hyperparameters = JointBCHyperparameters
    action_loss_weight: float  # the settings' types, for the attributes that read them

    def _build(self) -> None:
        self.model = SkipSumMLP(
            self.obs_dim, self.act_dim + self.obs_dim, self.hidden_dim, self.n_layers
        )

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss, action_loss, state_loss = batch.joint_mse(
            self.model(batch.obs), self.action_loss_weight
        )
        return loss, {"loss": loss, "action_loss": action_loss, "state_loss": state_loss}

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs)[:, : self.act_dim]
