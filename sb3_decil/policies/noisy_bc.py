"""NoisyBC: behaviour cloning on observations corrupted by Gaussian noise."""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.data.noise import row_noise_std
from sb3_decil.errors import HyperparameterError
from sb3_decil.policies.bc import BC
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter


@dataclass(frozen=True)
class NoisyBCHyperparameters(Hyperparameters):
    """The shared settings, plus:

    Attributes:
        noise_std: std of the input noise in normalized units (0.1 is a tenth of a dim's demo
            spread). Default 0.1; 0 is plain BC.
        noise_std_max: when set, each training row draws its std log-uniformly from
            [noise_std, noise_std_max] (same units; needs 0 < noise_std <= noise_std_max), so
            that one policy trains over a range of noise levels. Default None: every row has
            noise_std.
        clean_fraction: probability that a training row gets no noise at all (std 0), drawn
            per row, in [0, 1]. Default 0.
    """

    noise_std: float = hyperparameter(0.1, low=0.0)
    noise_std_max: float | None = hyperparameter(None, low=0.0, low_inclusive=False)
    clean_fraction: float = hyperparameter(0.0, low=0.0, high=1.0)

    def check(self) -> None:
        check_noise_range(self)


def check_noise_range(settings: NoisyBCHyperparameters) -> None:
    """HyperparameterError unless ``noise_std_max``, when set, has 0 < noise_std <=
    noise_std_max (a log-uniform range needs both ends > 0)."""
    if settings.noise_std_max is not None and not settings.noise_std_max >= settings.noise_std > 0:
        raise HyperparameterError(
            f"noise_std_max needs 0 < noise_std <= noise_std_max, got noise_std="
            f"{settings.noise_std}, noise_std_max={settings.noise_std_max}"
        )


class NoisyBC(BC):
    """BC trained on ``x + noise_std * N(0, I)``, in normalized units, noise redrawn every batch
    (with ``noise_std_max`` / ``clean_fraction``: a std drawn per row, see
    :class:`~sb3_decil.policies.noisy_bc.NoisyBCHyperparameters`).

    This is the intended version of the authors' NoisyBC: their code adds
    ``multiplier * raw_std`` to *normalized* states, which makes the noise about 100x weaker
    than stated, so their NoisyBC behaves like BC. Validation calls the same loss with its own
    fixed-seed generator, so ``val_*`` losses are losses on noisy inputs too (comparable from
    epoch to epoch, but not clean-input losses).
    """

    Hyperparameters = NoisyBCHyperparameters
    supports_discrete_actions = True
    # the settings' types, for the attributes that read them
    noise_std: float
    noise_std_max: float | None
    clean_fraction: float

    def _noisy(self, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``obs + std * N(0, I)``, std per row from :func:`row_noise_std` (``noise_std``
        without a range or clean rows), every draw from ``generator``."""
        noise = torch.randn(obs.shape, generator=generator, device=obs.device, dtype=obs.dtype)
        if self.noise_std_max is None and self.clean_fraction == 0.0:
            return obs + self.noise_std * noise
        settings = cast(NoisyBCHyperparameters, self.hyperparameters)
        std = row_noise_std(settings, obs, (*obs.shape[:-1], 1), generator)
        return obs + std * noise

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = batch.action_loss(self.actor(self._noisy(batch.obs, generator)))
        return loss, {"loss": loss}
