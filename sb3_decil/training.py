"""The one training loop shared by every sb3_decil policy.

Demonstrations are moved to the policy's device once, as normalized tensors, and indexed by
random mini-batches (no Dataset/DataLoader). Every randomness (batch order, noise) comes from
one seeded ``torch.Generator``, so the same seed gives the same weights.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
from tqdm.auto import tqdm

if TYPE_CHECKING:
    from sb3_decil.policy import ImitationPolicy

Batch = dict[str, torch.Tensor]
EpochCallback = Callable[[dict[str, float]], bool | None]

DEFAULT_GRADIENT_STEPS = 6000
"""Default budget: the paper's 1500 epochs x 4 batches of 1024 on 8 MetaWorld demos."""

MAX_VALIDATIONS = 100


def _batches(n: int, batch_size: int, generator: torch.Generator, device: torch.device):
    """Yield index tensors of one shuffled epoch; the last partial batch is kept."""
    order = torch.randperm(n, generator=generator, device=device)
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]


def _mean_losses(
    policy: ImitationPolicy, data: Batch, generator: torch.Generator, batch_size: int
) -> dict[str, float]:
    """Losses of ``policy`` on all of ``data`` (no gradient), averaged over rows."""
    n = next(iter(data.values())).shape[0]
    totals: dict[str, float] = {}
    with torch.no_grad():
        for start in range(0, n, batch_size):
            rows = slice(start, start + batch_size)
            _, parts = policy.compute_loss({k: v[rows] for k, v in data.items()}, generator)
            weight = min(batch_size, n - start) / n
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + float(value) * weight
    return totals


def train(
    policy: ImitationPolicy,
    train_data: Batch,
    val_data: Batch | None,
    *,
    n_epochs: int | None,
    batch_size: int,
    seed: int,
    progress_bar: bool,
    callback: EpochCallback | None = None,
) -> list[dict[str, float]]:
    """Train ``policy`` with Adam on ``train_data`` and return one log entry per epoch.

    Each entry has ``epoch``, ``steps`` and the mean training losses of that epoch; about
    ``MAX_VALIDATIONS`` entries spread over training (and always the last) also carry
    ``val_*`` losses on ``val_data``. ``callback(entry)`` returning False stops training.
    Ctrl-C stops training too and keeps the weights trained so far.
    """
    device = policy.device
    n = next(iter(train_data.values())).shape[0]
    batch_size = max(1, min(batch_size, n))
    steps_per_epoch = math.ceil(n / batch_size)
    if n_epochs is None:
        n_epochs = max(1, math.ceil(DEFAULT_GRADIENT_STEPS / steps_per_epoch))
    if n_epochs < 1:
        raise ValueError(f"n_epochs must be >= 1, got {n_epochs}")
    val_interval = max(1, n_epochs // MAX_VALIDATIONS)
    generator = torch.Generator(device=device).manual_seed(seed)
    optimizer = torch.optim.Adam(
        policy.parameters(), lr=policy.learning_rate, weight_decay=policy.weight_decay
    )
    log: list[dict[str, float]] = []
    steps = 0
    # Adam's second-moment estimates become subnormal floats late in training, which slows
    # CPU kernels ~4x; flushing them to zero changes nothing measurable in the result.
    torch.set_flush_denormal(True)
    policy.set_training_mode(True)
    bar = tqdm(
        range(n_epochs), desc=f"{type(policy).__name__}", unit="epoch", disable=not progress_bar
    )
    try:
        for epoch in bar:
            sums: dict[str, torch.Tensor] = {}
            for rows in _batches(n, batch_size, generator, device):
                loss, parts = policy.compute_loss(
                    {k: v[rows] for k, v in train_data.items()}, generator
                )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                steps += 1
                for key, value in parts.items():  # summed on the device: no sync per batch
                    sums[key] = sums.get(key, 0.0) + value.detach()
            entry: dict[str, Any] = {"epoch": epoch + 1, "steps": steps}
            entry.update({key: float(value) / steps_per_epoch for key, value in sums.items()})
            if val_data is not None and ((epoch + 1) % val_interval == 0 or epoch + 1 == n_epochs):
                policy.set_training_mode(False)
                val_generator = torch.Generator(device=device).manual_seed(seed + 1)
                val = _mean_losses(policy, val_data, val_generator, 4096)
                entry.update({f"val_{key}": value for key, value in val.items()})
                policy.set_training_mode(True)
            log.append(entry)
            if epoch % max(1, n_epochs // 200) == 0 or epoch + 1 == n_epochs:
                bar.set_postfix(loss=f"{entry['loss']:.4g}", refresh=False)
            if callback is not None and callback(entry) is False:
                break
    except KeyboardInterrupt:
        warnings.warn(
            f"training interrupted after {len(log)} of {n_epochs} epochs; the policy keeps the "
            "weights trained so far",
            stacklevel=3,
        )
    finally:
        bar.close()
        torch.set_flush_denormal(False)
        policy.set_training_mode(False)
    return log
