"""Sensor-noise augmentation of normalized training inputs, shared by the policies that train
on noisy observations (NoisyBC, RecurrentBC, DeCIL's unrolled filter training)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch


class NoiseRange(Protocol):
    """A training-noise setting, normalized units: ``noise_std``, or log-uniform in
    [noise_std, noise_std_max] when ``noise_std_max`` is set, 0 with probability
    ``clean_fraction``."""

    @property
    def noise_std(self) -> float: ...

    @property
    def noise_std_max(self) -> float | None: ...

    @property
    def clean_fraction(self) -> float: ...


@dataclass(frozen=True)
class SensorNoiseRange:
    """A :class:`NoiseRange` of its own (for settings named otherwise, e.g. DeCIL's
    ``unroll_noise_std``)."""

    noise_std: float
    noise_std_max: float | None = None
    clean_fraction: float = 0.0


def row_noise_std(
    settings: NoiseRange,
    like: torch.Tensor,
    shape: tuple[int, ...],
    generator: torch.Generator,
) -> torch.Tensor:
    """The input-noise std of each training row, in normalized units: a tensor of ``shape``
    (the rows' leading dims of ``like``, then 1s that broadcast over the rest) on ``like``'s
    device and dtype, log-uniform in [noise_std, noise_std_max] when ``noise_std_max`` is set
    (else noise_std), times 0 with probability ``clean_fraction``. Drawn from ``generator``
    only, in that order (nothing without a range or clean rows)."""
    options: dict[str, Any] = {"generator": generator, "device": like.device, "dtype": like.dtype}
    if settings.noise_std_max is None:
        std = torch.full(shape, settings.noise_std, device=like.device, dtype=like.dtype)
    else:
        ratio = settings.noise_std_max / settings.noise_std
        std = settings.noise_std * ratio ** torch.rand(shape, **options)
    if settings.clean_fraction > 0.0:
        std = std * (torch.rand(shape, **options) >= settings.clean_fraction)
    return std


def noisy_windows(
    settings: NoiseRange, windows: torch.Tensor, pad: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """``windows`` (B, W, obs_dim) of normalized observations, oldest first, plus i.i.d.
    Gaussian noise of one std per window (:func:`row_noise_std`); N(0, I) is drawn first, then
    the stds, all from ``generator``. The ``pad`` (B,) leading entries of a window that repeat
    its episode's first observation get that observation's noise (copies of one reading)."""
    noise = torch.randn(windows.shape, generator=generator, device=windows.device)
    std = row_noise_std(settings, windows, (*windows.shape[:-2], 1, 1), generator)
    if windows.shape[-2] > 1:
        positions = torch.arange(windows.shape[-2], device=windows.device)
        source = torch.maximum(positions, pad[..., None])
        noise = noise.gather(-2, source[..., None].expand(noise.shape))
    return windows + std * noise
