"""``TransitionBatch``: normalized transition tensors, the unit every loss consumes, and the
rows of training windows over demo episodes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
import torch
import torch.nn.functional as F

BatchT = TypeVar("BatchT", bound="TransitionBatch")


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

    def __getitem__(self: BatchT, rows: torch.Tensor | slice) -> BatchT:
        """The rows ``rows`` (an index tensor or a slice) of every field (a subclass's too)."""
        rows_of_fields = {
            field.name: None if value is None else value[rows]
            for field in dataclasses.fields(self)
            for value in (getattr(self, field.name),)
        }
        return type(self)(**cast(dict[str, Any], rows_of_fields))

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


@dataclass(frozen=True)
class WindowedTransitionBatch(TransitionBatch):
    """Normalized transitions plus, per row, the window of clean states that ends at its x_t.

    Attributes:
        windows: (B, W, obs_dim) x_{t-W+1}, ..., x_t of each row's episode, oldest first; before
            the episode's start its first state is repeated (:func:`window_rows`).
        window_pad: (B,) int64, how many leading entries of each window repeat that first state.
    """

    windows: torch.Tensor | None = None
    window_pad: torch.Tensor | None = None


def window_rows(episode_index: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """For transitions grouped by episode (``episode_index`` (N,), as
    :class:`~sb3_decil.data.demos.Demos` holds them): the (N, window) rows of each one's window,
    oldest first, clamped to its episode's first row, and the (N,) number of clamped leading
    entries."""
    index = np.arange(len(episode_index))
    begins = np.r_[True, episode_index[1:] != episode_index[:-1]]
    first = np.maximum.accumulate(np.where(begins, index, 0))
    back = np.arange(window - 1, -1, -1)
    rows = np.maximum(index[:, None] - back, first[:, None])
    pad = np.maximum(window - 1 - (index - first), 0)
    return rows, pad
