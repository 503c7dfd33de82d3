"""RecurrentBC: behaviour cloning through a GRU over the last observations, trained on windows
of demo episodes with sensor noise of a random level per window.

The action at step t is ``head([o_t, h_t])``, ``h_t`` the GRU's output after it has read the
window ``o_{t-W+1}, ..., o_t`` (W = ``window``) from a zero state, the episode's first
observation repeated before its start. Training unrolls the GRU over the same windows, one per
demo transition, and backpropagates through it (truncated BPTT over ``window`` steps); at run
time the window travels in ``predict``'s ``state``, so every action sees the history it was
trained on. Everything is in normalized units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sb3_decil.data.batch import window_rows
from sb3_decil.data.demos import Demos
from sb3_decil.data.noise import noisy_windows
from sb3_decil.deploy import GraphLayout, StateArray
from sb3_decil.nn import SkipSumMLP
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.hyperparameters import hyperparameter
from sb3_decil.policies.noisy_bc import NoisyBCHyperparameters


@dataclass(frozen=True)
class WindowBatch:
    """Windows of normalized demo observations, one per transition, on one device.

    Attributes:
        obs: (B, W, obs_dim) the observations o_{t-W+1}, ..., o_t of each row's episode, oldest
            first; before the episode's start its first observation is repeated.
        act: (B, act_dim) the expert actions a_t.
        pad: (B,) int64, how many leading entries of each window repeat the episode's first
            observation (0 once the episode has W observations up to t).
    """

    obs: torch.Tensor
    act: torch.Tensor
    pad: torch.Tensor

    def __len__(self) -> int:
        return self.obs.shape[0]

    @property
    def device(self) -> torch.device:
        """The device of the tensors."""
        return self.obs.device

    def __getitem__(self, rows: torch.Tensor | slice) -> WindowBatch:
        """The rows ``rows`` (an index tensor or a slice) of every field."""
        return WindowBatch(self.obs[rows], self.act[rows], self.pad[rows])


@dataclass(frozen=True)
class RecurrentBCHyperparameters(NoisyBCHyperparameters):
    """The shared settings, NoisyBC's noise settings applied per window, plus:

    Attributes:
        noise_std, noise_std_max, clean_fraction: the sensor-noise augmentation of each
            training window (as NoisyBC's per row, normalized units): one std per window,
            log-uniform in [noise_std, noise_std_max] (None: noise_std), 0 with probability
            clean_fraction, and i.i.d. Gaussian noise of that std on every reading in it.
            Defaults 0.1, 4.0 and 0.2.
        window: W, the number of observations each action sees (the current one included);
            also the truncated-BPTT length. Default 10. With 1 the policy has no memory.
        recurrent_dim: width of the GRU's state. Default 128.
    """

    noise_std_max: float | None = hyperparameter(4.0, low=0.0, low_inclusive=False)
    clean_fraction: float = hyperparameter(0.2, low=0.0, high=1.0)
    window: int = hyperparameter(10, low=1, high=10_000)
    recurrent_dim: int = hyperparameter(128, low=1, high=65_536)


class RecurrentBC(ImitationPolicy):
    """A GRU over the last ``window`` observations, then the paper's MLP head on [o_t, h_t];
    hyperparameters in :class:`~sb3_decil.policies.recurrent_bc.RecurrentBCHyperparameters`.

    Recurrent in SB3's sense: ``predict`` returns ``state = (history,)``, history (n_envs,
    window - 1, obs_dim) the previous observations in raw units, oldest first; pass it back
    with ``episode_start`` (n_envs,), which restarts an env's history at its new observation
    (also what ``state=None`` does).
    """

    Hyperparameters = RecurrentBCHyperparameters
    # the settings' types, for the attributes that read them
    window: int
    recurrent_dim: int

    def _build(self) -> None:
        self.encoder = nn.GRU(self.obs_dim, self.recurrent_dim, batch_first=True)
        self.actor = SkipSumMLP(
            self.obs_dim + self.recurrent_dim, self.act_dim, self.hidden_dim, self.n_layers
        )

    def act_on_windows(self, windows: torch.Tensor) -> torch.Tensor:
        """Normalized windows (..., W, obs_dim), oldest first -> normalized actions (...,
        act_dim) at each window's last observation (any leading dims, e.g. (B,))."""
        flat = windows.reshape(-1, *windows.shape[-2:])  # the GRU takes (B, W, obs_dim) only
        outputs, _ = self.encoder(flat)
        actions = self.actor(torch.cat([flat[:, -1], outputs[:, -1]], dim=-1))
        return actions.reshape(*windows.shape[:-2], self.act_dim)

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) -> (B, act_dim) as at an episode's first step (the window is ``obs``
        repeated)."""
        return self.act_on_windows(obs[:, None].expand(-1, self.window, -1))

    # ------------------------------------------------------------------ training
    def to_batch(self, demos: Demos) -> WindowBatch:
        """One window per transition of ``demos`` (:func:`~sb3_decil.data.batch.window_rows`),
        normalized, on the policy's device."""
        rows, pad = window_rows(demos.episode_index, self.window)
        device = self.device
        with torch.no_grad():
            obs = self.obs_normalizer(torch.as_tensor(demos.observations, device=device))
            act = self.action_normalizer(torch.as_tensor(demos.actions, device=device))
        rows_t = torch.as_tensor(rows, device=device)
        return WindowBatch(obs[rows_t], act, torch.as_tensor(pad, device=device))

    def noisy_windows(self, batch: WindowBatch, generator: torch.Generator) -> torch.Tensor:
        """``batch.obs`` plus the training noise, drawn from ``generator``
        (:func:`sb3_decil.data.noise.noisy_windows` with this policy's noise settings)."""
        settings = cast(RecurrentBCHyperparameters, self.hyperparameters)
        return noisy_windows(settings, batch.obs, batch.pad, generator)

    def compute_loss(
        self, batch: WindowBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = F.mse_loss(self.act_on_windows(self.noisy_windows(batch, generator)), batch.act)
        return loss, {"loss": loss}

    # ------------------------------------------------------------------ inference
    def _state_layout(self) -> tuple[StateArray, ...]:
        return (StateArray("history", (self.window - 1, self.obs_dim)),)

    def _predict_with_state(
        self,
        observation: torch.Tensor,
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        deterministic: bool,
    ) -> tuple[torch.Tensor, tuple[np.ndarray, ...]]:
        """Raw observations (n, obs_dim) and ``state = (history,)`` (see the class) -> (raw
        actions (n, act_dim), the new state)."""
        layout = self._state_layout()
        previous, starts = self._recurrent_inputs(state, episode_start, len(observation), layout)
        output, (history,) = self._window_update(observation, previous, starts)
        return self.action_normalizer.unnormalize(output), (history.cpu().numpy(),)

    def _window_update(
        self,
        observation: torch.Tensor,
        previous: tuple[torch.Tensor, ...] | None,
        starts: torch.Tensor | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor]]:
        """Raw observations (n, obs_dim), the previous ``(history,)`` (None: every env starts)
        and ``starts`` (n,) bool (None: no env starts) -> (normalized actions (n, act_dim), the new ``(history,)``)."""
        fresh = observation[:, None].expand(-1, self.window - 1, -1)
        history = fresh
        if previous is not None:
            history = previous[0]
            if starts is not None:
                history = torch.where(starts[:, None, None], fresh, history)
        window = torch.cat([history, observation[:, None]], dim=1)
        return self.act_on_windows(self.obs_normalizer(window)), (window[:, 1:],)

    def _export_layout(self) -> GraphLayout:
        return GraphLayout(state=self._state_layout())

    def _export_step(
        self,
        observation: torch.Tensor,
        state: tuple[torch.Tensor, ...],
        episode_start: torch.Tensor | None,
        noise: torch.Tensor | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        return self._window_update(observation, state, episode_start)
