"""Training a policy from demos: one run (:func:`fit`), or K runs of one configuration at once
(:func:`learn_many`).

What the trainer needs of a policy is the method hooks of
:class:`~sb3_decil.policies.base.ImitationPolicy`: ``to_batch`` (demos -> normalized tensors),
``_prepare`` (once per run), ``compute_loss(batch, generator)`` and ``configure_optimizers``.
The loop itself is :func:`sb3_decil.training.train`.

K runs share one loop: their parameters and buffers are stacked along a new first dim and the
method's own ``compute_loss`` runs on every run's slice at once under ``torch.func.vmap``. Each
run draws its randomness from its own generator (the ``generator`` passed to the loss stands for
"this run's generator"), so every run ends as it would alone, up to float rounding.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from torch import nn
from torch.func import vmap
from torch.overrides import TorchFunctionMode

from sb3_decil.callbacks import as_training_hooks
from sb3_decil.data.demos import Demos, as_demos
from sb3_decil.errors import MethodOutputError, checked_seed
from sb3_decil.spaces import warn_if_actions_beyond_bounds
from sb3_decil.training import check_budget, check_loss_output, train

if TYPE_CHECKING:
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_decil.policies.base import ImitationPolicy
    from sb3_decil.training import EpochCallback, TrainingHooks


def resolve_seed(policy: ImitationPolicy, seed: Any = None) -> int:
    """The training seed: ``seed`` (an int in [0, 2**63 - 1]), else the policy's ``seed``
    setting, else fresh entropy in [0, 2**31). ``ValueError`` for anything else."""
    if seed is not None:
        return checked_seed(seed)
    if policy.hyperparameters.seed is not None:
        return policy.hyperparameters.seed
    return int(cast(int, np.random.SeedSequence().entropy) % 2**31)  # fresh entropy: an int


def prepare(
    policy: ImitationPolicy,
    demos: Demos | Any,
    val_demos: Demos | Any | None = None,
    seed: int | None = None,
) -> tuple[Any, Any | None, int]:
    """What precedes the loop: check the demos against the policy's spaces, resolve the seed,
    fit the normalizers (first training only), take the demos' ``env_id`` where the policy
    has none, run ``_prepare``. Returns (train batch,
    validation batch or None, seed)."""
    demos = as_demos(demos)
    val_demos = None if val_demos is None else as_demos(val_demos)
    for data in (demos, val_demos):
        if data is not None:
            data.check_spaces(policy.observation_space, policy.action_space)
    seed = resolve_seed(policy, seed)
    warn_if_actions_beyond_bounds(demos.actions, policy.action_space)
    if not policy.is_fitted:
        policy.fit_normalizers(demos)
    else:
        warn_if_outside_normalizers(policy, demos)
    if policy.env_id is None:
        policy.env_id = demos.env_id
    train_data = policy.to_batch(demos)
    policy._prepare(train_data)
    return train_data, None if val_demos is None else policy.to_batch(val_demos), seed


MISFIT_LIMIT = 3.0
"""A dim of new demos whose mean lies this many fitted scales from the fitted mean, or whose
std is this many times the fitted scale, is outside the normalizers (a warning says so)."""


def warn_if_outside_normalizers(policy: ImitationPolicy, demos: Demos) -> None:
    """Warn when demos for a policy trained before lie outside the normalizers of its first
    training (see :data:`MISFIT_LIMIT`): they are not refitted, so such demos (another scale,
    another env) reach the networks far outside what they were trained on."""
    data = [("state", demos.states(), policy.obs_normalizer)]
    if not policy.discrete_actions:
        data.append(("action", demos.actions, policy.action_normalizer))
    for what, values, normalizer in data:
        if normalizer.mode == "none":
            continue
        shift, spread = normalizer.misfit(values)
        worst = int(np.argmax(np.maximum(shift, spread)))
        if max(shift[worst], spread[worst]) > MISFIT_LIMIT:
            warnings.warn(
                f"these demos' {what}s lie outside the normalizers fitted on the first training "
                f"(dim {worst}: mean {shift[worst]:.3g} fitted scales from the fitted mean, std "
                f"{spread[worst]:.3g} times the fitted scale); the normalizers are kept. To "
                "train on data of another scale, build a fresh policy, or call "
                "policy.fit_normalizers(demos) first (the trained weights then see other inputs)",
                UserWarning,
                stacklevel=5,  # the caller of learn_from_demos
            )


def fit(
    policy: ImitationPolicy,
    demos: Demos | Any,
    *,
    n_epochs: int | None = None,
    batch_size: int = 1024,
    val_demos: Demos | Any | None = None,
    seed: int | None = None,
    progress_bar: bool = False,
    callback: EpochCallback | BaseCallback | list[BaseCallback] | TrainingHooks | None = None,
    gradient_steps: int | None = None,
) -> list[dict[str, float]]:
    """Train ``policy`` on ``demos``: what ``policy.learn_from_demos`` runs (same arguments and
    log). Every argument is checked before the policy changes."""
    hooks = as_training_hooks(callback, policy)
    check_budget(n_epochs, gradient_steps, batch_size)
    train_data, val_data, seed = prepare(policy, demos, val_demos, seed)
    return train(
        policy,
        policy.compute_loss,
        policy.configure_optimizers(),
        train_data,
        val_data,
        n_epochs=n_epochs,
        gradient_steps=gradient_steps,
        batch_size=batch_size,
        seed=seed,
        progress_bar=progress_bar,
        callback=hooks,
    )


# ---------------------------------------------------------------------------- K runs
RANDOM_FACTORIES = frozenset(
    {torch.randn, torch.rand, torch.randint, torch.randperm, torch.normal, torch.bernoulli}
)
"""The draws a K-run loss may make from its ``generator``: tensors of a given shape (no tensor
arguments), e.g. ``torch.randn(x.shape, generator=generator, device=x.device)``."""

_GLOBAL_RNG_OPS = frozenset(
    {
        torch.randn_like,
        torch.rand_like,
        torch.randint_like,
        torch.multinomial,
        torch.poisson,
        torch.nn.functional.dropout,
        torch.nn.functional.dropout1d,
        torch.nn.functional.dropout2d,
        torch.nn.functional.alpha_dropout,
        torch.Tensor.normal_,
        torch.Tensor.uniform_,
        torch.Tensor.bernoulli_,
        torch.Tensor.random_,
        torch.Tensor.exponential_,
    }
)


class NotBatchableError(TypeError):
    """A policy's loss cannot run for K runs at once (``learn_many`` then trains the runs one
    after another)."""


def _first_run(output: Any) -> Any:
    """Run 0's slice of every tensor in a vmapped output (tuples and dicts walked)."""
    if isinstance(output, torch.Tensor):
        return output[0]
    if isinstance(output, tuple):
        return tuple(_first_run(value) for value in output)
    if isinstance(output, dict):
        return {key: _first_run(value) for key, value in output.items()}
    return output


class _PerRunRandomness(TorchFunctionMode):
    """Inside the vmapped K-run loss: a draw from ``marker`` becomes each run's draw from its own
    generator (K draws of the requested shape, then this run's one); any other random call is
    refused, since it could not be each run's own."""

    def __init__(self, marker: torch.Generator, generators: Sequence[torch.Generator]) -> None:
        super().__init__()
        self.marker = marker
        self.generators = list(generators)
        self.run_index: torch.Tensor | None = None

    def __torch_function__(
        self, func: Callable, types: Any, args: tuple = (), kwargs: dict | None = None
    ) -> Any:
        kwargs = kwargs or {}
        generator = kwargs.get("generator")
        if generator is self.marker:
            if func not in RANDOM_FACTORIES or any(isinstance(a, torch.Tensor) for a in args):
                raise NotBatchableError(
                    f"{getattr(func, '__name__', func)} with tensor arguments cannot draw each "
                    "run's own numbers; draw a tensor of a given shape (torch.randn, rand, "
                    "randint, randperm) from the generator and transform it"
                )
            draws = [func(*args, **{**kwargs, "generator": g}) for g in self.generators]
            return torch.stack(draws)[self.run_index]
        if func in _GLOBAL_RNG_OPS or (func in RANDOM_FACTORIES and generator is None):
            raise NotBatchableError(
                f"{getattr(func, '__name__', func)} draws from torch's global generator: a loss "
                "must draw its randomness from the generator it is given"
            )
        return func(*args, **kwargs)


class StackedBatch:
    """K runs' batches of one type (a dataclass of tensors with rows first), each field
    stacked to (K, N, ...); indexing with rows (K, b) gives run k the rows ``rows[k]`` of its
    own data."""

    def __init__(self, batch_type: type, fields: dict[str, torch.Tensor | None]) -> None:
        self.batch_type = batch_type
        self.fields = fields

    @classmethod
    def stack(cls, batches: Sequence[Any]) -> StackedBatch:
        """Stack the runs' batches (one type, equal lengths). A field that is None in some runs
        (``action_executed``: every row was executed) is filled with True there."""
        batch_type = type(batches[0])
        if not dataclasses.is_dataclass(batch_type) or any(
            type(b) is not batch_type for b in batches
        ):
            raise NotBatchableError(
                f"K runs need batches of one dataclass type, got {sorted({type(b).__name__ for b in batches})}"
            )
        fields: dict[str, torch.Tensor | None] = {}
        for field in dataclasses.fields(batch_type):
            values = [getattr(b, field.name) for b in batches]
            present = [v for v in values if v is not None]
            if not present:
                fields[field.name] = None
                continue
            if len(present) < len(values):
                if present[0].dtype != torch.bool:
                    raise NotBatchableError(f"{field.name} is None in some runs only")
                values = [
                    torch.ones(len(b), dtype=torch.bool, device=present[0].device)
                    if v is None
                    else v
                    for b, v in zip(batches, values, strict=True)
                ]
            fields[field.name] = torch.stack(values)
        return cls(batch_type, fields)

    def _first(self) -> torch.Tensor:
        return next(v for v in self.fields.values() if v is not None)

    def __len__(self) -> int:
        return self._first().shape[1]

    @property
    def device(self) -> torch.device:
        """The device of the stacked fields."""
        return self._first().device

    def __getitem__(self, rows: torch.Tensor) -> StackedBatch:
        k, n = rows.shape[0], len(self)
        offsets = torch.arange(0, k * n, n, device=rows.device)[:, None]
        flat = (rows + offsets).reshape(-1)  # one index_select per field: faster than v[runs, rows]

        def take(v: torch.Tensor) -> torch.Tensor:
            return (
                v.reshape(k * n, *v.shape[2:])
                .index_select(0, flat)
                .reshape(*rows.shape, *v.shape[2:])
            )

        return StackedBatch(
            self.batch_type,
            {name: None if v is None else take(v) for name, v in self.fields.items()},
        )


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.shape == b.shape and bool(torch.equal(a.detach().cpu(), b.detach().cpu()))
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b))
    return not (isinstance(a, numbers.Number) and isinstance(b, numbers.Number)) or a == b


def _check_plain_attributes(policies: Sequence[ImitationPolicy]) -> None:
    """:class:`NotBatchableError` when a plain attribute (not a parameter or buffer: a number,
    array or tensor that ``_prepare`` set, say) differs between runs: the stacked module would
    give every run the first run's value."""
    first, *others = [policy.plain_attributes() for policy in policies]
    for name, value in first.items():
        for other in others:
            if not _same_value(value, other.get(name)):
                raise NotBatchableError(
                    f"{type(policies[0]).__name__}.{name} differs between runs but is a plain "
                    "attribute, which the runs trained at once would share: keep it in a buffer "
                    "(register_buffer(..., persistent=False))"
                )


class RunStack:
    """K policies of one class and settings as one module: a copy of the first whose parameters
    and buffers hold every run's, stacked along a new first dim. ``loss`` runs the class's
    ``compute_loss`` for every run at once; ``export`` copies run k's tensors into policy k."""

    def __init__(self, policies: Sequence[ImitationPolicy]) -> None:
        _check_plain_attributes(policies)
        self.policies = list(policies)
        template = policies[0]
        self.module = copy.deepcopy(template)
        self._marker = torch.Generator()
        self._output_checked = False
        # where each stacked tensor lives: (its module's _parameters or _buffers, its name)
        self._slots: list[tuple[dict, str]] = []
        for name, _ in template.named_parameters():
            owner, attribute = self._owner(name)
            stacked = torch.stack([p.get_parameter(name).detach() for p in policies])
            owner._parameters[attribute] = nn.Parameter(stacked)
            self._slots.append((owner._parameters, attribute))
        for name, _ in template.named_buffers():
            owner, attribute = self._owner(name)
            owner._buffers[attribute] = torch.stack([p.get_buffer(name) for p in policies])
            self._slots.append((owner._buffers, attribute))
        self._stacked = [store[attribute] for store, attribute in self._slots]

    def _owner(self, name: str) -> tuple[nn.Module, str]:
        module_path, _, attribute = name.rpartition(".")
        return self.module.get_submodule(module_path), attribute

    def loss(
        self, batch: StackedBatch, generators: list[torch.Generator]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(sum of the K run losses, parts: ``"loss"`` that sum and ``"run_<part>"`` (K,))."""
        randomness = _PerRunRandomness(self._marker, generators)
        names = [name for name, v in batch.fields.items() if v is not None]
        absent = {name: None for name, v in batch.fields.items() if v is None}
        n_stacked = len(self._stacked)

        def one_run(*tensors: torch.Tensor) -> Any:
            # one flat tuple in: vmap's input handling is per leaf (stacked weights, fields, run)
            randomness.run_index = tensors[-1]
            for (store, attribute), tensor in zip(self._slots, tensors, strict=False):
                store[attribute] = tensor  # this run's slice, a view into the stacked tensor
            fields = dict(zip(names, tensors[n_stacked:-1], strict=True))
            try:
                with randomness:  # entered inside vmap: its own bookkeeping stays outside
                    return self.module.compute_loss(
                        batch.batch_type(**fields, **absent), self._marker
                    )
            finally:
                for (store, attribute), tensor in zip(self._slots, self._stacked, strict=True):
                    store[attribute] = tensor

        output = vmap(one_run, randomness="same")(
            *self._stacked,
            *(cast(torch.Tensor, batch.fields[name]) for name in names),  # the fields not None
            torch.arange(len(generators), device=batch.device),
        )
        if not self._output_checked:  # vmap stacked each run's output: run 0's is one run's
            check_loss_output(_first_run(output), f"{type(self.module).__name__}.compute_loss")
            self._output_checked = True
        losses, parts = output
        total = losses.sum()
        return total, {"loss": total, **{f"run_{k}": v.detach() for k, v in parts.items()}}

    def probe(self, batch: StackedBatch, generators: list[torch.Generator]) -> None:
        """Run the K-run loss once on copies of the generators (their streams are untouched);
        :class:`NotBatchableError` (with the cause) when the loss cannot run batched."""
        copies = [torch.Generator(device=g.device).set_state(g.get_state()) for g in generators]
        n = min(len(batch), 64)
        rows = torch.arange(n, device=copies[0].device).expand(len(generators), n)
        try:
            self.loss(batch[rows], copies)
        except (NotBatchableError, MethodOutputError):
            raise
        except Exception as error:  # noqa: BLE001 - vmap refuses many constructs; each is the cause
            raise NotBatchableError(f"{type(error).__name__}: {error}") from error

    @torch.no_grad()
    def export(self) -> None:
        """Copy each run's parameters and buffers into its policy."""
        stacked = dict(self.module.named_parameters()) | dict(self.module.named_buffers())
        for k, policy in enumerate(self.policies):
            for name, tensor in (*policy.named_parameters(), *policy.named_buffers()):
                tensor.copy_(stacked[name][k])


def _check_runs(policies: Sequence[ImitationPolicy], demos: Sequence[Any]) -> None:
    for name, value in (("policies", policies), ("demos", demos)):
        if isinstance(value, nn.Module | Demos) or not isinstance(value, Sequence):
            raise TypeError(
                f"{name} must be a list with one entry per run (K runs), got {type(value).__name__}"
            )
    if not policies or len(policies) != len(demos):
        raise ValueError(
            f"need one demo set per policy and at least one run, got {len(policies)} policies "
            f"and {len(demos)} demo sets"
        )
    first = policies[0]
    for policy in policies:
        if not (isinstance(policy, nn.Module) and hasattr(policy, "compute_loss")):
            raise TypeError(f"every run must be an sb3_decil policy, got {type(policy).__name__}")
        same_settings = type(policy) is type(first) and dataclasses.replace(
            policy.hyperparameters, seed=None
        ) == dataclasses.replace(first.hyperparameters, seed=None)
        if not same_settings:
            raise ValueError("every run must be the same class with the same settings but seed")
        if (policy.observation_space, policy.action_space, policy.device) != (
            first.observation_space,
            first.action_space,
            first.device,
        ):
            raise ValueError("every run must have the same spaces and device")
    if len({id(p) for p in policies}) != len(policies):
        raise ValueError("a policy appears twice among the runs")


def learn_many(
    policies: Sequence[ImitationPolicy],
    demos: Sequence[Any],
    n_epochs: int | None = None,
    batch_size: int = 1024,
    seeds: Sequence[int | None] | None = None,
    progress_bar: bool = False,
    gradient_steps: int | None = None,
) -> list[list[dict[str, float]]]:
    """Train K policies on their own demos at once; each ends as ``learn_from_demos`` with
    the same seed would leave it (up to float rounding).

    Args:
        policies: K untrained or trained policies of one class with equal settings but
            ``seed`` (any :class:`~sb3_decil.policies.base.ImitationPolicy` subclass).
        demos: K demo sets (Demos or imitation data) with the same number of transitions.
        n_epochs, batch_size, gradient_steps: as in ``learn_from_demos`` (shared by the runs).
        seeds: K training seeds (None entries: that policy's seed, else fresh entropy).
        progress_bar: one tqdm bar for all runs.

    Returns:
        K training logs, as ``learn_from_demos`` returns them (no validation losses).

    A loss that cannot run batched (see :data:`RANDOM_FACTORIES`; e.g. one that calls
    ``torch.autograd.grad``) trains its runs one after another, with a warning.
    """
    _check_runs(policies, demos)
    check_budget(n_epochs, gradient_steps, batch_size)  # all checked before any state changes
    seeds = [None] * len(policies) if seeds is None else list(seeds)
    if len(seeds) != len(policies):
        raise ValueError(f"got {len(seeds)} seeds for {len(policies)} policies")
    demos = [as_demos(data) for data in demos]
    for policy, data, seed in zip(policies, demos, seeds, strict=True):
        data.check_spaces(policy.observation_space, policy.action_space)
        resolve_seed(policy, seed)
    sizes = {len(data) for data in demos}
    if len(sizes) != 1:
        raise ValueError(f"every run needs the same number of transitions, got {sorted(sizes)}")
    prepared = [
        prepare(policy, data, None, seed)
        for policy, data, seed in zip(policies, demos, seeds, strict=True)
    ]
    resolved = [seed for _, _, seed in prepared]
    budget: dict[str, Any] = {
        "n_epochs": n_epochs,
        "gradient_steps": gradient_steps,
        "batch_size": batch_size,
    }
    try:
        stack = RunStack(policies)
        batch = StackedBatch.stack([train_data for train_data, _, _ in prepared])
        # the probe's generators on the data's device, as the loop's (training.train)
        probe = [torch.Generator(device=batch.device).manual_seed(s) for s in resolved]
        stack.probe(batch, probe)
    except NotBatchableError as error:
        warnings.warn(
            f"{type(policies[0]).__name__}'s loss cannot run for K runs at once ({error}): "
            "training the runs one after another",
            stacklevel=2,
        )
        return [
            _train_prepared(policy, train_data, seed, budget, progress_bar)
            for policy, (train_data, _, seed) in zip(policies, prepared, strict=True)
        ]
    try:
        log = train(
            stack.module,
            stack.loss,
            stack.module.configure_optimizers(),
            batch,
            seed=resolved,
            progress_bar=progress_bar,
            description=f"{type(policies[0]).__name__} x{len(policies)}",
            **budget,
        )
    finally:
        stack.export()  # also after a divergence (last finite weights) or Ctrl-C
    return [_run_log(log, k) for k in range(len(policies))]


def _train_prepared(
    policy: ImitationPolicy,
    train_data: Any,
    seed: int,
    budget: dict[str, Any],
    progress_bar: bool,
) -> list[dict[str, float]]:
    return train(
        policy,
        policy.compute_loss,
        policy.configure_optimizers(),
        train_data,
        seed=seed,
        progress_bar=progress_bar,
        **budget,
    )


def _run_log(log: list[dict[str, Any]], k: int) -> list[dict[str, float]]:
    """Run ``k``'s entries of a K-run log (its ``run_<part>`` values as ``<part>``)."""
    return [
        {
            "epoch": entry["epoch"],
            "steps": entry["steps"],
            **{
                key[len("run_") :]: value[k]
                for key, value in entry.items()
                if key.startswith("run_")
            },
        }
        for entry in log
    ]


__all__ = [
    "NotBatchableError",
    "RunStack",
    "StackedBatch",
    "fit",
    "learn_many",
    "prepare",
    "resolve_seed",
]
