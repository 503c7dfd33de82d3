"""Building blocks shared by every method: the paper's MLP and the in-policy normalizer."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

NORMALIZATIONS = ("standard", "paper", "none")
PAPER_EPS = 1e-8
NORMALIZED_LIMIT = 1e20
"""Normalized values are clamped to this magnitude, far beyond real data (the paper's
normalization, dividing by ``std + 1e-8``, maps a unit change on a dim that is constant in the
demos to 1e8)."""


def column_mean_std(data: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each column's mean and population std (ddof=0) of ``data`` (N, D), in float64: (D,) each,
    from one float64 copy (two passes; torch's ``Tensor.std`` is several times slower on CPU)."""
    centred = data.to(torch.float64, copy=True)
    mean = centred.mean(dim=0)
    centred -= mean
    return mean, centred.square_().mean(dim=0).sqrt_()


class SkipSumMLP(nn.Module):
    """The DeCIL paper's MLP: ``n_layers`` ReLU layers of equal width, all hidden activations
    summed, then tanh, then a linear head.

    Shapes: input (B, in_dim) -> output (B, out_dim). The tanh bounds the readout features, so
    outputs stay bounded for any input magnitude.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int = 256, n_layers: int = 4) -> None:
        super().__init__()
        if n_layers < 1 or hidden_dim < 1:
            raise ValueError(
                f"need n_layers >= 1 and hidden_dim >= 1, got {n_layers}, {hidden_dim}"
            )
        widths = [in_dim] + [hidden_dim] * n_layers
        self.hidden = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.head = nn.Linear(hidden_dim, out_dim)
        # the layers' parameter dicts, read at each call (what is swapped in there is used)
        # (nn.Linear always holds a "weight"; the dicts' declared values are Parameter | None)
        self._layer_parameters = [
            cast(dict[str, torch.Tensor], layer._parameters) for layer in self.hidden
        ]
        self._head_parameters = cast(dict[str, torch.Tensor], self.head._parameters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # F.linear on the layers' weights: what nn.Linear runs, without a module call or a
        # Module.__getattr__ per layer (together half of a one-observation forward's Python time)
        total: torch.Tensor | None = None
        for parameters in self._layer_parameters:
            x = torch.relu(F.linear(x, parameters["weight"], parameters["bias"]))
            total = x if total is None else total + x
        head = self._head_parameters
        assert total is not None  # n_layers >= 1
        return F.linear(torch.tanh(total), head["weight"], head["bias"])


class Normalizer(nn.Module):
    """Per-dimension affine normalization held as buffers (so it is saved with the policy).

    Modes:
    - ``"standard"`` (default): ``(x - mean) / max(std, std_floor)``. A dimension that never
      varies in the demos is divided by ``std_floor`` (raw units), not by ~0, so noise on it
      is amplified at most ``1 / std_floor`` times.
    - ``"paper"``: the authors' ``(x - mean) / (std + 1e-8)``. On a dimension that
      is constant in the demos (MetaWorld's zero-padded object slots), sensor noise of size n
      reaches the network as n * 1e8: this is what makes BC "collapse" at tiny noise levels.
    - ``"none"``: identity.
    """

    mean: torch.Tensor
    scale: torch.Tensor
    fitted: torch.Tensor

    def __init__(self, dim: int, mode: str = "standard", std_floor: float = 1e-2) -> None:
        super().__init__()
        if mode not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {mode!r}")
        if not std_floor > 0:
            raise ValueError(f"std_floor must be > 0, got {std_floor}")
        self.mode = mode
        self.std_floor = float(std_floor)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        self.is_fitted = False
        """``fitted`` as a Python bool (kept in step by ``fit`` and ``load_state_dict``)."""

    def fit(self, data: np.ndarray) -> None:
        """Set mean and scale from ``data`` of shape (N, dim) (population std, ddof=0)."""
        mean, std = column_mean_std(torch.as_tensor(np.asarray(data)))
        if self.mode == "standard":
            scale = torch.clamp(std, min=self.std_floor)
        elif self.mode == "paper":
            scale = std + PAPER_EPS
        else:
            mean, scale = torch.zeros_like(mean), torch.ones_like(std)
        self.mean.copy_(mean)
        self.scale.copy_(scale)
        self.fitted.fill_(True)
        self.is_fitted = True

    def misfit(self, data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far ``data`` (N, dim) lies from the fit, per dim in scale units: (dim,) the
        distance of its mean from the fitted mean and (dim,) its std over the fitted scale."""
        mean, std = column_mean_std(torch.as_tensor(np.asarray(data)))
        scale = self.scale.detach().cpu().double()
        shift = (mean - self.mean.detach().cpu().double()).abs() / scale
        return shift.numpy(), (std / scale).numpy()

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any) -> None:
        super()._load_from_state_dict(state_dict, prefix, *args)
        if self.fitted.device.type != "meta":
            self.is_fitted = bool(self.fitted)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw units -> normalized units, clamped to +-:data:`NORMALIZED_LIMIT` (an input near
        float32's range would otherwise reach the networks as inf and come out NaN)."""
        # the buffers read from their dict (what is swapped in there is used), without a
        # Module.__getattr__ per buffer on every call
        buffers = cast(dict[str, torch.Tensor], self._buffers)
        z = torch.sub(x, buffers["mean"]).div_(buffers["scale"])  # (x - mean) / scale
        return z.clamp_(-NORMALIZED_LIMIT, NORMALIZED_LIMIT)

    def unnormalize(self, z: torch.Tensor) -> torch.Tensor:
        """Normalized units -> raw units."""
        buffers = cast(dict[str, torch.Tensor], self._buffers)
        return torch.mul(z, buffers["scale"]).add_(buffers["mean"])  # z * scale + mean

    def extra_repr(self) -> str:
        return f"dim={self.mean.numel()}, mode={self.mode!r}, std_floor={self.std_floor}"
