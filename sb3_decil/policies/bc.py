"""Behaviour cloning: one MLP regressing the expert action from the observation."""

from __future__ import annotations

import torch

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.nn import SkipSumMLP
from sb3_decil.policies.base import ImitationPolicy


class BC(ImitationPolicy):
    """Behaviour cloning, pi(x_t) -> a_t, trained with MSE in normalized units.

    Same network, normalization and optimizer as DeCIL (paper Sec. IV); its hyperparameters
    are the shared ones (:class:`sb3_decil.policies.hyperparameters.Hyperparameters`). With a
    Discrete action space the network outputs one logit per action, trained with
    cross-entropy.
    """

    supports_discrete_actions = True

    def _build(self) -> None:
        self.actor = SkipSumMLP(self.obs_dim, self.act_dim, self.hidden_dim, self.n_layers)

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = batch.action_loss(self.actor(batch.obs))
        return loss, {"loss": loss}

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)
