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
        act: (B, act_dim) the expert actions a_t, or (B,) int64 class indices in [0, n) for a
            Discrete action space.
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

    @property
    def device(self) -> torch.device:
        """The device of the tensors."""
        return self.obs.device

    def __getitem__(self, rows: torch.Tensor | slice) -> TransitionBatch:
        """The rows ``rows`` (an index tensor or a slice) of every field."""
        executed = None if self.action_executed is None else self.action_executed[rows]
        return TransitionBatch(self.obs[rows], self.act[rows], self.next_obs[rows], executed)

    def action_loss(self, output: torch.Tensor) -> torch.Tensor:
        """The loss of predicted actions ``output`` (B, act_dim) against ``act``: their MSE for
        continuous actions, the cross-entropy of logits (B, n) for class indices (B,)."""
        if self.act.dtype.is_floating_point:
            return F.mse_loss(output, self.act)
        return F.cross_entropy(output, self.act)

    def joint_mse(
        self, output: torch.Tensor, action_weight: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loss, action loss, next-state MSE)`` of a joint prediction ``output``
        (B, act_dim + obs_dim) = [a_t, x_{t+1}] (act_dim logits for a Discrete action space):
        loss = w * action loss (:meth:`action_loss`: MSE, or cross-entropy) + (1 - w) *
        next-state MSE (:meth:`next_state_mse`), w = ``action_weight``."""
        act_dim = output.shape[-1] - self.next_obs.shape[-1]
        action = self.action_loss(output[:, :act_dim])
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
