"""Building blocks shared by every method: the paper's MLP and the in-policy normalizer."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

NORMALIZATIONS = ("standard", "paper", "none")
PAPER_EPS = 1e-8
NORMALIZED_LIMIT = 1e20
"""Normalized values are clamped to this magnitude; no data or noise level of the studies comes
within twelve orders of magnitude of it (the paper's normalization reaches ~1e8)."""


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # F.linear on the layers' weights: what nn.Linear runs, without a module call per layer
        # (~2 us each, a third of a one-observation predict's overhead)
        total = 0.0
        for layer in self.hidden:
            x = torch.relu(F.linear(x, layer.weight, layer.bias))
            total = total + x
        head = self.head
        return F.linear(torch.tanh(total), head.weight, head.bias)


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

    def fit(self, data: np.ndarray) -> None:
        """Set mean and scale from ``data`` of shape (N, dim) (population std, ddof=0)."""
        data = np.asarray(data, dtype=np.float64)
        mean, std = data.mean(axis=0), data.std(axis=0)
        if self.mode == "standard":
            scale = np.maximum(std, self.std_floor)
        elif self.mode == "paper":
            scale = std + PAPER_EPS
        else:
            mean, scale = np.zeros_like(mean), np.ones_like(std)
        self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        self.fitted.fill_(True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw units -> normalized units, clamped to +-:data:`NORMALIZED_LIMIT` (an input near
        float32's range would otherwise reach the networks as inf and come out NaN)."""
        z = torch.sub(x, self.mean).div_(self.scale)  # (x - mean) / scale, one allocation
        return z.clamp_(-NORMALIZED_LIMIT, NORMALIZED_LIMIT)

    def unnormalize(self, z: torch.Tensor) -> torch.Tensor:
        """Normalized units -> raw units."""
        return torch.mul(z, self.scale).add_(self.mean)  # z * scale + mean, one allocation

    def extra_repr(self) -> str:
        return f"dim={self.mean.numel()}, mode={self.mode!r}, std_floor={self.std_floor}"


SMALL_GEMM = 8192
"""Below this many multiply-adds per model (rows x in x out), or with one output, torch's CPU
``addmm`` (``nn.Linear``) leaves the BLAS gemm that ``baddbmm`` runs, measured up to 384 with
torch 2.13 on an Intel CPU; :class:`BatchedSkipSumMLP` then runs ``F.linear`` per model to stay
bit-identical there (other CPUs' kernels may differ in the last bits)."""


class BatchedSkipSumMLP(nn.Module):
    """``n_models`` independent :class:`SkipSumMLP` of one shape as one module: stacked weights
    and batched matmuls (``torch.baddbmm``), so K small runs cost one kernel per layer.

    Shapes: input (K, B, in_dim) -> output (K, B, out_dim); model k sees only ``x[k]``.
    Parameters ``weight_i`` (K, out, in) and ``bias_i`` (K, 1, out), i over the hidden layers
    and then the head. On CPU each model's output and gradients equal its ``SkipSumMLP``'s bit
    for bit (``baddbmm`` runs the same GEMM per model as ``nn.Linear``'s ``addmm``; layers below
    :data:`SMALL_GEMM` run ``F.linear`` per model).
    """

    def __init__(
        self, n_models: int, in_dim: int, out_dim: int, hidden_dim: int = 256, n_layers: int = 4
    ) -> None:
        super().__init__()
        if n_models < 1 or n_layers < 1 or hidden_dim < 1:
            raise ValueError(
                f"need n_models, n_layers, hidden_dim >= 1, got {n_models}, {n_layers}, "
                f"{hidden_dim}"
            )
        widths = [in_dim] + [hidden_dim] * n_layers + [out_dim]
        self.n_models, self.n_layers = n_models, n_layers
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            self.register_parameter(f"weight_{i}", nn.Parameter(torch.empty(n_models, b, a)))
            self.register_parameter(f"bias_{i}", nn.Parameter(torch.zeros(n_models, 1, b)))

    def _layer(self, i: int, x: torch.Tensor) -> torch.Tensor:
        weight, bias = getattr(self, f"weight_{i}"), getattr(self, f"bias_{i}")
        out_dim, in_dim = weight.shape[1:]
        if out_dim == 1 or x.shape[1] * in_dim * out_dim <= SMALL_GEMM:
            # addmm takes other kernels (gemv, a small-size gemm) here: run it per model
            return torch.stack(
                [F.linear(x[k], weight[k], bias[k, 0]) for k in range(self.n_models)]
            )
        return torch.baddbmm(bias, x, weight.transpose(1, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        total = 0.0
        for i in range(self.n_layers):
            x = torch.relu(self._layer(i, x))
            total = total + x
        return self._layer(self.n_layers, torch.tanh(total))

    def _linears(self, mlp: SkipSumMLP) -> list[nn.Linear]:
        linears = [*mlp.hidden, mlp.head]
        if len(linears) != self.n_layers + 1:
            raise ValueError(f"expected {self.n_layers} hidden layers, got {len(mlp.hidden)}")
        return linears

    @torch.no_grad()
    def load_model(self, k: int, mlp: SkipSumMLP) -> None:
        """Copy ``mlp``'s weights into model ``k`` (shapes must match)."""
        for i, linear in enumerate(self._linears(mlp)):
            getattr(self, f"weight_{i}")[k].copy_(linear.weight)
            getattr(self, f"bias_{i}")[k, 0].copy_(linear.bias)

    @torch.no_grad()
    def export_model(self, k: int, mlp: SkipSumMLP) -> SkipSumMLP:
        """Copy model ``k``'s weights into ``mlp`` (an ordinary SkipSumMLP) and return it."""
        for i, linear in enumerate(self._linears(mlp)):
            linear.weight.copy_(getattr(self, f"weight_{i}")[k])
            linear.bias.copy_(getattr(self, f"bias_{i}")[k, 0])
        return mlp

    @classmethod
    def stack(cls, mlps: list[SkipSumMLP]) -> BatchedSkipSumMLP:
        """The K ``mlps`` (same shape) as one batched module, weights copied, on their device."""
        first = mlps[0]
        batched = cls(
            len(mlps),
            first.hidden[0].in_features,
            first.head.out_features,
            first.hidden[0].out_features,
            len(first.hidden),
        ).to(first.head.weight.device)
        for k, mlp in enumerate(mlps):
            batched.load_model(k, mlp)
        return batched
