"""``TransitionBatch``: normalized transition tensors, the unit every loss consumes."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class TransitionBatch:
    """Normalized transitions on one device.

    Attributes:
        obs: (B, obs_dim) the states x_t.
        act: (B, act_dim) the expert actions a_t.
        next_obs: (B, obs_dim) the states x_{t+1}.
        action_executed: (B,) bool, whether x_{t+1} was reached by executing a_t (False for
            DAgger steps where the learner's action was executed); None: every row was.
    """

    obs: torch.Tensor
    act: torch.Tensor
    next_obs: torch.Tensor
    action_executed: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.obs.shape[0]

    def __getitem__(self, rows: torch.Tensor | slice) -> TransitionBatch:
        """The rows ``rows`` (an index tensor or a slice) of every field."""
        executed = None if self.action_executed is None else self.action_executed[rows]
        return TransitionBatch(self.obs[rows], self.act[rows], self.next_obs[rows], executed)

    def joint_mse(
        self, output: torch.Tensor, action_weight: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loss, action MSE, next-state MSE)`` of a joint prediction ``output``
        (B, act_dim + obs_dim) = [a_t, x_{t+1}]: loss = w * action MSE + (1 - w) * next-state
        MSE (:meth:`next_state_mse`), w = ``action_weight``."""
        act_dim = self.act.shape[-1]
        action = F.mse_loss(output[:, :act_dim], self.act)
        state = self.next_state_mse(output[:, act_dim:])
        return action_weight * action + (1 - action_weight) * state, action, state

    def next_state_mse(self, predicted: torch.Tensor) -> torch.Tensor:
        """MSE of predicted next states (B, obs_dim) against ``next_obs``, over the rows whose
        x_{t+1} follows a_t only; 0 with a gradient when no row qualifies."""
        if self.action_executed is None:
            return F.mse_loss(predicted, self.next_obs)
        weight = self.action_executed.to(predicted.dtype)[:, None]
        total = ((predicted - self.next_obs).square() * weight).sum()
        return total / (weight.sum() * predicted.shape[1]).clamp(min=1.0)
