"""NoisyBC: behaviour cloning on observations corrupted by Gaussian noise (spec 2.2)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from gymnasium import spaces

from sb3_decil.bc import BC
from sb3_decil.training import Batch


class NoisyBC(BC):
    """BC trained on ``x + noise_std * N(0, I)``, in normalized units, noise redrawn every batch.

    This is the intended version of the authors' NoisyBC. Their code adds
    ``multiplier * raw_std`` to *normalized* states (spec B4), which makes the noise about 100x
    weaker than stated, so their NoisyBC behaves like BC. Here the std is applied in the units
    the network sees: on a dim whose demo std is at least ``std_floor``, 0.1 is a tenth of
    that dim's spread.

    The noise comes from the training generator. ``compute_loss`` is also what validation
    calls, with its own fixed-seed generator, so the ``val_*`` losses are losses on noisy
    inputs too (deterministic across epochs). They are comparable from epoch to epoch, but they
    are not clean-input losses (the authors validated on clean inputs).

    Args:
        observation_space, action_space: 1-D Box spaces.
        noise_std: std of the input noise in normalized units. Default 0.1, the scale the
            authors' sensitivity analysis favours for DeCIL's noise. On Intersection (10 demos,
            default nets, training seed 0, 100 case-1 episodes from seed 10000; BC 13.73,
            expert 14.98, s.e.m. ~0.5) NoisyBC scored 14.73 at 0.05, 14.31 at 0.1, 13.94 at
            0.2, 13.74 at 0.5 and 12.57 at 1.0: a small gain over BC below ~0.2 and harm at
            1.0. One training seed does not separate 0.05 from 0.1, so we kept 0.1.
        **kwargs: shared settings of :class:`sb3_decil.policy.ImitationPolicy`.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        noise_std: float = 0.1,
        **kwargs: Any,
    ) -> None:
        if not noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.noise_std = noise_std
        super().__init__(observation_space, action_space, **kwargs)

    def _noisy(self, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``obs + noise_std * N(0, I)``, with the noise drawn from ``generator``."""
        noise = torch.randn(obs.shape, generator=generator, device=obs.device, dtype=obs.dtype)
        return obs + self.noise_std * noise

    def compute_loss(
        self, batch: Batch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = F.mse_loss(self.actor(self._noisy(batch["obs"], generator)), batch["act"])
        return loss, {"loss": loss}
