"""The one training loop shared by every sb3_decil method.

Data lives on the model's device as one normalized
:class:`~sb3_decil.data.batch.TransitionBatch`, indexed by random mini-batches (no
Dataset/DataLoader). Every randomness (batch order, noise) comes from one seeded
``torch.Generator``, so the same seed gives the same weights. What a method brings is a loss
function and its optimizers; logging, validation, the progress bar, callbacks and Ctrl-C
handling live here once.
"""

from __future__ import annotations

import contextlib
import contextvars
import inspect
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, TypeVar

import torch
from torch import nn
from tqdm.auto import tqdm

from sb3_decil.errors import (
    HyperparameterError,
    MethodOutputError,
    TrainingDivergedError,
    is_int,
    short_repr,
)

BatchT = TypeVar("BatchT")
BatchT_co = TypeVar("BatchT_co", covariant=True)


class Batch(Protocol[BatchT_co]):
    """What :func:`train` takes as data: rows of tensors on one device, such as a
    :class:`~sb3_decil.data.batch.TransitionBatch`; ``batch[rows]`` (an index tensor, or a slice for one run) is what
    the loss function gets."""

    def __len__(self) -> int: ...

    @property
    def device(self) -> torch.device: ...

    def __getitem__(self, rows: Any) -> BatchT_co: ...


LossFunction = Callable[[BatchT, Any], tuple[torch.Tensor, dict[str, torch.Tensor]]]
"""(batch, generator) -> (scalar loss to minimize, named parts to log, ``"loss"`` included);
the generator is a ``torch.Generator``, or a list of K for K runs (:func:`train`'s ``seed``)."""

EpochCallback = Callable[[dict[str, float]], bool | None]
"""Called with each epoch's log entry; returning False stops training."""


class TrainingHooks:
    """The events of one :func:`train` run; override what you need (each is a no-op here).

    ``on_training_start(info)`` once, with ``info`` = ``n_epochs``, ``steps_per_epoch``,
    ``total_steps``, ``batch_size``, ``n_transitions``; ``on_epoch_start(epoch)`` (1-based);
    ``on_step(steps, parts)`` after each gradient step (``steps`` counted from 1, ``parts`` the
    batch's loss tensors, still on the device); ``on_epoch_end(entry)`` with the epoch's log
    entry; ``on_training_end()`` always, also after a stop or Ctrl-C. ``on_step`` or
    ``on_epoch_end`` returning False stops training at once (a stop mid-epoch still logs the
    partial epoch). A hook may run the model (e.g. evaluate it): the loop puts it back in
    training mode afterwards.
    """

    def on_training_start(self, info: dict[str, int]) -> None:  # noqa: B027  (no-op default)
        """Called once before the first gradient step."""

    def on_epoch_start(self, epoch: int) -> None:  # noqa: B027
        """Called before epoch ``epoch`` (1-based)."""

    def on_step(self, steps: int, parts: dict[str, torch.Tensor]) -> bool | None:
        """Called after gradient step ``steps``; False stops training."""
        return None

    def on_epoch_end(self, entry: dict[str, float]) -> bool | None:
        """Called with each epoch's log entry; False stops training."""
        return None

    def on_training_end(self) -> None:  # noqa: B027
        """Called once when training ends, however it ends."""


class EpochFunctionHooks(TrainingHooks):
    """An :data:`EpochCallback` function as hooks: it is called at each epoch's end."""

    def __init__(self, function: EpochCallback) -> None:
        self.function = function

    def on_epoch_end(self, entry: dict[str, float]) -> bool | None:
        return self.function(entry)


def as_hooks(callback: EpochCallback | TrainingHooks | None) -> TrainingHooks | None:
    """``callback`` as :class:`TrainingHooks`: hooks as they are, a function wrapped in
    :class:`EpochFunctionHooks`, None as None; ``TypeError`` for anything else."""
    if callback is None or isinstance(callback, TrainingHooks):
        return callback
    if isinstance(callback, type):
        raise TypeError(
            f"callback is the class {callback.__name__}: pass an instance, "
            f"{callback.__name__}(...), or a function entry -> bool | None"
        )
    if callable(callback):
        try:
            inspect.signature(callback).bind({})
        except TypeError:
            raise TypeError(
                "a callback function is called with one argument, each epoch's log entry (a "
                f"dict); {callback!r} cannot take it"
            ) from None
        except ValueError:  # no signature to check (a builtin)
            pass
        return EpochFunctionHooks(callback)
    raise TypeError(
        "callback must be a function entry -> bool | None, a TrainingHooks or None, got "
        f"{type(callback).__name__}"
    )


_INTERRUPTS_PROPAGATE = contextvars.ContextVar("sb3_decil_interrupts_propagate", default=False)
"""Whether a Ctrl-C in a training loop must reach the caller (set by the blocks below)."""


@contextlib.contextmanager
def interrupts_propagate() -> Iterator[None]:
    """Inside the block no training loop keeps Ctrl-C to itself: the ``KeyboardInterrupt``
    stops everything and reaches the caller (what the CLI runs its commands in)."""
    token = _INTERRUPTS_PROPAGATE.set(True)
    try:
        yield
    finally:
        _INTERRUPTS_PROPAGATE.reset(token)


class TrainingInterrupted(KeyboardInterrupt):
    """The Ctrl-C that stopped :func:`train` inside a block that lets interrupts through;
    ``log`` holds the entries of the epochs it finished (what ``train`` would have returned)."""

    def __init__(self, log: list[dict[str, Any]]) -> None:
        super().__init__(f"training interrupted after {len(log)} epochs")
        self.log = log


@contextlib.contextmanager
def stop_on_interrupt(describe: Callable[[], str], stacklevel: int = 4) -> Iterator[None]:
    """A block of training that one Ctrl-C stops as a whole (e.g. DART's iterations): the
    loops inside warn and let the interrupt through; here it becomes the warning
    ``describe()`` and the block ends, keeping what was trained so far, unless an enclosing
    block lets interrupts propagate (:func:`interrupts_propagate`, or an outer ``stop_on_interrupt``)."""
    outer = _INTERRUPTS_PROPAGATE.get()
    token = _INTERRUPTS_PROPAGATE.set(True)
    try:
        yield
    except KeyboardInterrupt:
        if outer:
            raise
        warnings.warn(describe(), stacklevel=stacklevel)
    finally:
        _INTERRUPTS_PROPAGATE.reset(token)


DEFAULT_GRADIENT_STEPS = 6000
"""Default budget in gradient steps (the paper's 1500 epochs x 4 batches of 1024 on 8 MetaWorld
demos)."""

MAX_VALIDATIONS = 100
"""Validation runs on about this many epochs spread over training (and always the last)."""


MAX_BUDGET = 10**12
"""Most epochs, or gradient steps, one training may be given."""


def positive_int(name: str, value: Any, high: int | None = None) -> int:
    """``value`` as an int >= 1 (numpy ints accepted), and <= ``high`` when given, or
    :class:`~sb3_decil.errors.HyperparameterError` (a ``ValueError``) naming it."""
    if not is_int(value) or value < 1 or (high is not None and value > high):
        bound = "" if high is None else f" and <= {high}"
        raise HyperparameterError(f"{name} must be an integer >= 1{bound}, got {short_repr(value)}")
    return int(value)


def check_budget(n_epochs: Any, gradient_steps: Any, batch_size: Any = None) -> None:
    """``ValueError`` unless at most one of ``n_epochs`` and ``gradient_steps`` is given and it
    is an integer in [1, :data:`MAX_BUDGET`], and ``batch_size`` (when given) is an integer
    >= 1 (callers check before they change any state)."""
    if n_epochs is not None and gradient_steps is not None:
        raise ValueError(
            f"give n_epochs or gradient_steps, not both (got {n_epochs} and {gradient_steps})"
        )
    budget = (
        ("n_epochs", n_epochs),
        ("gradient_steps", gradient_steps),
        ("batch_size", batch_size),
    )
    for name, value in budget:
        if value is not None:
            positive_int(name, value, None if name == "batch_size" else MAX_BUDGET)


class _LastFinite:
    """The weights to fall back to if training diverges: copies of ``model``'s state at the end
    of the last two epochs whose loss was finite, refreshed in place after each such epoch (one
    ``copy_`` per tensor into the older copy, no state-dict walk: on tiny networks trained one
    step per epoch the walk and the clones cost ~10% of the training). The newer copy was not
    evaluated yet (the next epoch's first batch is), so :meth:`restore` takes it only where that
    loss was finite, else the older one, whose next epoch's loss was finite throughout."""

    def __init__(self, model: nn.Module) -> None:
        self.live = model.state_dict()  # detached views of the parameters and buffers
        self.latest = {name: tensor.clone() for name, tensor in self.live.items()}
        self.previous = {name: tensor.clone() for name, tensor in self.live.items()}
        self.epochs = (0, 0)
        """The epochs whose end ``latest`` and ``previous`` hold (0: before training)."""

    @torch.no_grad()
    def refresh(self, epoch: int) -> None:
        self.previous, self.latest = self.latest, self.previous
        for name, tensor in self.live.items():
            self.latest[name].copy_(tensor)
        self.epochs = (epoch, self.epochs[0])

    def restore(self, model: nn.Module, latest_gave_finite_loss: bool) -> int:
        """Load the fallback weights into ``model``; returns the epoch they ended."""
        if latest_gave_finite_loss:
            model.load_state_dict(self.latest)
            return self.epochs[0]
        model.load_state_dict(self.previous)
        return self.epochs[1]


def default_epochs(
    n_transitions: int, batch_size: int, gradient_steps: int = DEFAULT_GRADIENT_STEPS
) -> int:
    """Epochs giving at least ``gradient_steps`` gradient steps (default
    :data:`DEFAULT_GRADIENT_STEPS`)."""
    return max(1, math.ceil(gradient_steps / math.ceil(n_transitions / batch_size)))


Generators = torch.Generator | list[torch.Generator]
"""One generator, or one per run when K runs train as one batched model."""


def _generators(seed: int | Sequence[int], device: torch.device) -> Generators:
    """A generator seeded with ``seed``, or a list of them for a sequence of K seeds."""
    if isinstance(seed, Sequence):
        return [torch.Generator(device=device).manual_seed(int(s)) for s in seed]
    return torch.Generator(device=device).manual_seed(seed)


def _batches(
    n: int, batch_size: int, generator: Generators, device: torch.device
) -> Iterator[torch.Tensor]:
    """Index tensors of one shuffled epoch, (b,), or (K, b) with one permutation per generator
    of a list (each run's order is the one it would have alone); the last partial batch is kept."""
    if isinstance(generator, list):
        order = torch.stack([torch.randperm(n, generator=g, device=device) for g in generator])
        for start in range(0, n, batch_size):
            yield order[:, start : start + batch_size]
        return
    order = torch.randperm(n, generator=generator, device=device)
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]


def check_loss_output(output: Any, what: str = "the loss function") -> None:
    """:class:`~sb3_decil.errors.MethodOutputError` unless ``output`` is (a 0-dim tensor, a dict
    of tensors with ``"loss"``): what :data:`LossFunction` returns."""
    if not (isinstance(output, tuple) and len(output) == 2):
        raise MethodOutputError(
            f"{what} must return (loss, parts): a scalar tensor and a dict of named tensors "
            f"with 'loss', got {type(output).__name__} {short_repr(output)}"
        )
    loss, parts = output
    if not isinstance(loss, torch.Tensor) or loss.ndim != 0:
        shape = tuple(loss.shape) if isinstance(loss, torch.Tensor) else type(loss).__name__
        raise MethodOutputError(
            f"{what} must return a scalar loss (a 0-dim tensor: average over the batch, e.g. "
            f"reduction='mean'), got {shape}"
        )
    if not isinstance(parts, dict) or "loss" not in parts:
        raise MethodOutputError(
            f"{what} must return its named parts as a dict with 'loss' among them, got "
            f"{short_repr(parts)}"
        )
    for name, value in parts.items():
        if not isinstance(value, torch.Tensor):
            raise MethodOutputError(
                f"{what}'s part {name!r} must be a tensor, got {type(value).__name__}"
            )


def _global_rng_states(device: torch.device) -> list[torch.Tensor]:
    """torch's global generator states that a loss on ``device`` could draw from."""
    states = [torch.random.get_rng_state()]
    if device.type == "cuda":
        states.append(torch.cuda.get_rng_state(device))
    return states


def _first_loss(
    loss_fn: LossFunction[BatchT], batch: BatchT, generator: Any, device: torch.device
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The first step's ``loss_fn(batch, generator)``, its output checked
    (:func:`check_loss_output`), with a warning when it drew from torch's global generator
    (then the same seed does not give the same weights)."""
    before = _global_rng_states(device)
    output = loss_fn(batch, generator)
    check_loss_output(output)
    after = _global_rng_states(device)
    if not all(torch.equal(a, b) for a, b in zip(before, after, strict=True)):
        warnings.warn(
            "the loss drew from torch's global random generator (torch.randn_like, dropout, "
            "...): the same seed will not give the same weights. Draw its noise from the "
            "generator it is given, e.g. torch.randn(x.shape, generator=generator, "
            "device=x.device)",
            UserWarning,
            stacklevel=2,
        )
    return output


def _epoch_mean(total: torch.Tensor, steps: int) -> float | list[float]:
    """A summed loss part over ``steps`` batches as a float (a list for per-run parts (K,))."""
    if total.ndim > 0:
        return [value / steps for value in total.tolist()]
    return float(total) / steps


def mean_losses(
    loss_fn: LossFunction[BatchT],
    data: Batch[BatchT],
    generator: torch.Generator,
    batch_size: int = 4096,
) -> dict[str, float]:
    """Loss parts of ``loss_fn`` on all of ``data`` (no gradient), averaged over rows."""
    n = len(data)
    totals: dict[str, float] = {}
    with torch.no_grad():
        for start in range(0, n, batch_size):
            _, parts = loss_fn(data[start : start + batch_size], generator)
            weight = min(batch_size, n - start) / n
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + float(value) * weight
    return totals


def _flush_denormal_enabled() -> bool:
    """Whether torch currently flushes subnormal floats to zero (torch has no getter)."""
    return bool(torch.tensor([1e-323], dtype=torch.float64)[0] == 0)


@contextlib.contextmanager
def flush_denormal() -> Iterator[None]:
    """Flush subnormal floats to zero inside the block, then restore the previous setting.

    Adam's second-moment estimates become subnormal late in training, which slows CPU kernels;
    flushing them to zero leaves the result unchanged in practice.
    """
    previous = _flush_denormal_enabled()
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(previous)


def train(
    model: nn.Module,
    loss_fn: LossFunction[BatchT],
    optimizers: Sequence[torch.optim.Optimizer],
    train_data: Batch[BatchT],
    val_data: Batch[BatchT] | None = None,
    *,
    n_epochs: int | None = None,
    gradient_steps: int | None = None,
    batch_size: int = 1024,
    seed: int | Sequence[int] = 0,
    progress_bar: bool = False,
    callback: EpochCallback | TrainingHooks | None = None,
    description: str | None = None,
) -> list[dict[str, float]]:
    """Minimize ``loss_fn`` over mini-batches of ``train_data``; return one log entry per epoch.

    Args:
        model: the module trained (put in training mode during the loop, eval mode after).
        loss_fn: see :data:`LossFunction`; its gradient is applied by every optimizer.
        optimizers: stepped after each backward pass, in order.
        train_data, val_data: normalized transitions on the model's device (``val_data``:
            one run only).
        n_epochs: passes over the data (default :func:`default_epochs`).
        gradient_steps: the budget in gradient steps instead (the last epoch may be partial);
            give ``n_epochs`` or ``gradient_steps``, not both.
        batch_size: rows per gradient step (capped at the data size).
        seed: seeds the one generator of batch order and noise; K seeds (a batched model of
            K runs, :func:`sb3_decil.trainer.learn_many`) give K generators, (K, b) batch rows and a list
            of K generators passed to ``loss_fn``; its parts other than ``"loss"`` (the scalar
            minimized) may then be (K,), logged as lists.
        progress_bar: a tqdm bar over epochs.
        callback: an :data:`EpochCallback` or :class:`TrainingHooks` (per-step events too).
        description: the bar's label (default: the model's class name).

    Each entry has ``epoch``, ``steps`` and the mean training losses of that epoch; about
    :data:`MAX_VALIDATIONS` entries (and the last) also carry ``val_*`` losses on ``val_data``.
    Ctrl-C stops training with a warning and keeps the weights trained so far (inside
    :func:`interrupts_propagate` or :func:`stop_on_interrupt` it then reaches that block too).
    """
    n = len(train_data)
    if n < 1:
        raise ValueError("train_data is empty")
    if val_data is not None and isinstance(seed, Sequence):
        raise ValueError("val_data needs one run: K seeds (a batched model) take none")
    batch_size = min(positive_int("batch_size", batch_size), n)
    steps_per_epoch = math.ceil(n / batch_size)
    check_budget(n_epochs, gradient_steps)
    if gradient_steps is not None:
        total_steps = int(gradient_steps)
        n_epochs = math.ceil(total_steps / steps_per_epoch)
    else:
        n_epochs = default_epochs(n, batch_size) if n_epochs is None else int(n_epochs)
        total_steps = n_epochs * steps_per_epoch
    hooks = as_hooks(callback)
    device = train_data.device
    val_interval = max(1, n_epochs // MAX_VALIDATIONS)
    generator = _generators(seed, device)
    log: list[dict[str, float]] = []
    steps = 0
    bar = tqdm(
        total=n_epochs,
        desc=description or type(model).__name__,
        unit="epoch",
        disable=not progress_bar,
    )
    model.train(True)
    stop = False
    last_finite = _LastFinite(model)
    try:
        if hooks is not None:
            hooks.on_training_start(
                {
                    "n_epochs": n_epochs,
                    "steps_per_epoch": steps_per_epoch,
                    "total_steps": total_steps,
                    "batch_size": batch_size,
                    "n_transitions": n,
                }
            )
        with flush_denormal():
            for epoch in range(n_epochs):
                if hooks is not None:
                    hooks.on_epoch_start(epoch + 1)
                    model.train(True)
                sums: dict[str, torch.Tensor] = {}
                epoch_steps = 0
                first_loss = None  # the loss at the weights the epoch started from
                for rows in _batches(n, batch_size, generator, device):
                    if steps == 0:
                        loss, parts = _first_loss(loss_fn, train_data[rows], generator, device)
                    else:
                        loss, parts = loss_fn(train_data[rows], generator)
                    if first_loss is None:
                        first_loss = loss.detach()
                    for optimizer in optimizers:
                        optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    for optimizer in optimizers:
                        optimizer.step()
                    steps += 1
                    epoch_steps += 1
                    for key, value in parts.items():  # summed on the device: no sync per batch
                        sums[key] = sums.get(key, 0.0) + value.detach()
                    if hooks is not None:
                        stop = hooks.on_step(steps, parts) is False
                        if not model.training:
                            model.train(True)
                        if stop:
                            break
                    if steps == total_steps:  # the budget ends within the last epoch
                        break
                entry: dict[str, Any] = {"epoch": epoch + 1, "steps": steps}
                entry.update({key: _epoch_mean(value, epoch_steps) for key, value in sums.items()})
                if not math.isfinite(entry.get("loss", 0.0)):
                    started_finite = first_loss is not None and bool(first_loss.isfinite().all())
                    kept = last_finite.restore(model, started_finite)
                    raise TrainingDivergedError(
                        f"the training loss became {entry['loss']} in epoch {epoch + 1}; the "
                        f"model keeps the weights of epoch {kept}, the last whose loss was "
                        "finite (lower the learning rate?)"
                    )
                last_finite.refresh(epoch + 1)
                if val_data is not None and (
                    (epoch + 1) % val_interval == 0 or epoch + 1 == n_epochs or stop
                ):
                    model.train(False)
                    assert not isinstance(seed, Sequence)  # checked above: val_data, one run
                    val_generator = torch.Generator(device=device).manual_seed(seed + 1)
                    val = mean_losses(loss_fn, val_data, val_generator)
                    entry.update({f"val_{key}": value for key, value in val.items()})
                    model.train(True)
                log.append(entry)
                if epoch % max(1, n_epochs // 200) == 0 or epoch + 1 == n_epochs:
                    bar.set_postfix(loss=f"{entry['loss']:.4g}", refresh=False)
                bar.update(1)  # an epoch that a stop cut short counts: it ran
                if stop:
                    break
                if hooks is not None:
                    stop = hooks.on_epoch_end(entry) is False
                    model.train(True)
                    if stop:
                        break
    except KeyboardInterrupt:
        warnings.warn(
            f"training interrupted after {len(log)} of {n_epochs} epochs; the model keeps the "
            "weights trained so far",
            stacklevel=3,
        )
        if _INTERRUPTS_PROPAGATE.get():  # inside a block that one Ctrl-C stops as a whole
            raise TrainingInterrupted(log) from None
    finally:
        bar.close()
        model.train(False)
        if hooks is not None:
            hooks.on_training_end()
    return log
