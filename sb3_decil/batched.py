"""K runs of one policy configuration trained at once, as one batched model.

A study trains the same configuration for many seeds; with the paper's tiny Intersection nets
Python and kernel-launch overhead dominate each step. :func:`learn_many` takes K ordinary,
untrained policies of one class and configuration (their seeds may differ) and K demo sets of
equal size, fits each policy's normalizers on its own demos, then trains all K in one
:func:`sb3_decil.training.train` loop: the networks are stacked into
:class:`~sb3_decil.nn.BatchedSkipSumMLP` (one ``baddbmm`` per layer for all runs), each run
keeps its own generator (batch order, noise), and the summed loss gives each run exactly its
own gradient. Afterwards every policy holds its trained weights and is an ordinary policy
(``predict``, ``save``). On CPU each run equals ``policy.learn_from_demos`` with the same seed
up to float rounding: bit for bit where the BLAS sums batched and single matmuls alike (the
Intel CPUs it was first measured on), ~1e-8 apart on an AMD EPYC (``tests/test_batched.py``).

    policies = [BC(obs_space, act_space, seed=s) for s in range(10)]
    logs = learn_many(policies, [demos_for(s) for s in range(10)], n_epochs=300)

Supported: :class:`~sb3_decil.policies.bc.BC`, :class:`~sb3_decil.policies.noisy_bc.NoisyBC`,
:class:`~sb3_decil.policies.joint_bc.JointBC` and :class:`~sb3_decil.policies.decil.DeCIL`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.data.demos import Demos, as_demos
from sb3_decil.nn import BatchedSkipSumMLP
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.bc import BC
from sb3_decil.policies.decil import DeCIL
from sb3_decil.policies.joint_bc import JointBC
from sb3_decil.policies.noisy_bc import NoisyBC
from sb3_decil.training import check_budget, train


@dataclass(frozen=True)
class StackedBatch:
    """Normalized transitions of K runs: ``obs`` and ``next_obs`` (K, N, obs_dim), ``act``
    (K, N, act_dim), ``action_executed`` (K, N) bool or None (every row of every run)."""

    obs: torch.Tensor
    act: torch.Tensor
    next_obs: torch.Tensor
    action_executed: torch.Tensor | None = None

    @classmethod
    def stack(cls, batches: Sequence[TransitionBatch]) -> StackedBatch:
        """The runs' batches (equal lengths) stacked along a new first dim."""
        executed = [b.action_executed for b in batches]
        if all(e is None for e in executed):
            stacked_executed = None
        else:
            stacked_executed = torch.stack(
                [
                    torch.ones(len(b), dtype=torch.bool, device=b.obs.device) if e is None else e
                    for b, e in zip(batches, executed, strict=True)
                ]
            )
        return cls(
            torch.stack([b.obs for b in batches]),
            torch.stack([b.act for b in batches]),
            torch.stack([b.next_obs for b in batches]),
            stacked_executed,
        )

    def __len__(self) -> int:
        return self.obs.shape[1]

    def __getitem__(self, rows: torch.Tensor) -> StackedBatch:
        """Rows (K, b): run k takes ``rows[k]`` of its own data."""
        runs = torch.arange(self.obs.shape[0], device=rows.device)[:, None]
        executed = None if self.action_executed is None else self.action_executed[runs, rows]
        return StackedBatch(
            self.obs[runs, rows], self.act[runs, rows], self.next_obs[runs, rows], executed
        )

    def run(self, k: int) -> TransitionBatch:
        """Run ``k``'s rows as an ordinary batch."""
        executed = None if self.action_executed is None else self.action_executed[k]
        return TransitionBatch(self.obs[k], self.act[k], self.next_obs[k], executed)


class _Batched(nn.Module):
    """The K policies' networks stacked; ``loss`` returns (sum of the K run losses, parts with
    ``"loss"`` that sum and ``"run_<part>"`` (K,) per run)."""

    def __init__(self, policies: Sequence[ImitationPolicy]) -> None:
        super().__init__()
        self.policies = list(policies)  # plain list: not submodules (not trained through here)

    def run_losses(
        self, batch: StackedBatch, generators: list[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def loss(
        self, batch: StackedBatch, generators: list[torch.Generator]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        runs = self.run_losses(batch, generators)
        total = runs["loss"].sum()
        return total, {"loss": total, **{f"run_{k}": v.detach() for k, v in runs.items()}}

    def export(self) -> None:
        """Copy each run's trained weights into its policy."""
        raise NotImplementedError


class _BatchedBC(_Batched):
    def __init__(self, policies: Sequence[BC]) -> None:
        super().__init__(policies)
        self.actor = BatchedSkipSumMLP.stack([p.actor for p in policies])

    def run_losses(
        self, batch: StackedBatch, generators: list[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        predicted = self.actor(self._inputs(batch, generators))
        # one F.mse_loss per run: the same reduction and backward kernel as BC alone
        losses = [F.mse_loss(predicted[k], batch.act[k]) for k in range(len(generators))]
        return {"loss": torch.stack(losses)}

    def _inputs(self, batch: StackedBatch, generators: list[torch.Generator]) -> torch.Tensor:
        """The actor's (K, B, obs_dim) inputs: the observations."""
        return batch.obs

    def export(self) -> None:
        for k, policy in enumerate(self.policies):
            self.actor.export_model(k, policy.actor)


class _BatchedNoisyBC(_BatchedBC):
    def _inputs(self, batch: StackedBatch, generators: list[torch.Generator]) -> torch.Tensor:
        """NoisyBC's noisy observations, run k's noise from its own generator."""
        pairs = enumerate(zip(self.policies, generators, strict=True))
        return torch.stack([policy._noisy(batch.obs[k], g) for k, (policy, g) in pairs])


class _BatchedJointBC(_Batched):
    def __init__(self, policies: Sequence[JointBC]) -> None:
        super().__init__(policies)
        self.model = BatchedSkipSumMLP.stack([p.model for p in policies])

    def run_losses(
        self, batch: StackedBatch, generators: list[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        out = self.model(batch.obs)
        w = self.policies[0].action_loss_weight
        # JointBC.compute_loss per run
        loss, action, state = (
            torch.stack(parts)
            for parts in zip(
                *(batch.run(k).joint_mse(out[k], w) for k in range(len(generators))), strict=True
            )
        )
        return {"loss": loss, "action_loss": action, "state_loss": state}

    def export(self) -> None:
        for k, policy in enumerate(self.policies):
            self.model.export_model(k, policy.model)


class _BatchedDeCIL(_Batched):
    def __init__(self, policies: Sequence[DeCIL]) -> None:
        super().__init__(policies)
        self.dynamics = BatchedSkipSumMLP.stack([p.dynamics for p in policies])
        self.denoiser = BatchedSkipSumMLP.stack([p.denoiser for p in policies])

    def _denoise(self, obs: torch.Tensor, corrupted: torch.Tensor) -> torch.Tensor:
        """:meth:`DeCIL._denoise` on (K, B, .) tensors."""
        out = self.denoiser(torch.cat([obs, corrupted], dim=2))
        return self.policies[0].add_residual(out, obs, corrupted)

    def run_losses(
        self, batch: StackedBatch, generators: list[torch.Generator]
    ) -> dict[str, torch.Tensor]:
        first = self.policies[0]
        runs = [batch.run(k) for k in range(len(generators))]
        predicted = self.dynamics(batch.obs)
        corrupted, contexts, dynamics_losses = [], [], []
        for k, (policy, run, generator) in enumerate(
            zip(self.policies, runs, generators, strict=True)
        ):
            # DeCIL.compute_loss for run k, in its order of draws from its own generator
            target = policy._target(run)
            if first.variant == "joint":
                dynamics_losses.append(policy._weighted_loss(predicted[k], run))
            else:
                dynamics_losses.append(run.next_state_mse(predicted[k]))
            context, noisy = policy.corrupt(run, target, generator)
            corrupted.append(noisy)
            contexts.append(context)
        denoised = self._denoise(torch.stack(contexts), torch.stack(corrupted))
        denoiser_losses = [
            policy._weighted_loss(denoised[k], run)
            for k, (policy, run) in enumerate(zip(self.policies, runs, strict=True))
        ]
        dynamics, denoiser = torch.stack(dynamics_losses), torch.stack(denoiser_losses)
        return {"loss": dynamics + denoiser, "dynamics_loss": dynamics, "denoiser_loss": denoiser}

    def export(self) -> None:
        for k, policy in enumerate(self.policies):
            self.dynamics.export_model(k, policy.dynamics)
            self.denoiser.export_model(k, policy.denoiser)


BATCHED: dict[type[ImitationPolicy], type[_Batched]] = {
    BC: _BatchedBC,
    NoisyBC: _BatchedNoisyBC,
    JointBC: _BatchedJointBC,
    DeCIL: _BatchedDeCIL,
}
"""The policy classes :func:`learn_many` can batch (exact class, not subclasses)."""


def _check_runs(policies: Sequence[ImitationPolicy], demos: Sequence[Any]) -> type[_Batched]:
    for name, value, single in (("policies", policies, ImitationPolicy), ("demos", demos, Demos)):
        if isinstance(value, single) or not isinstance(value, Sequence):
            raise TypeError(
                f"{name} must be a list with one entry per run (K runs), got {type(value).__name__}"
            )
    if not policies or len(policies) != len(demos):
        raise ValueError(
            f"need one demo set per policy and at least one run, got {len(policies)} policies "
            f"and {len(demos)} demo sets"
        )
    cls = type(policies[0])
    if cls not in BATCHED:
        raise TypeError(
            f"learn_many batches {sorted(c.__name__ for c in BATCHED)}, not {cls.__name__}"
        )
    reference = dataclasses.replace(policies[0].hyperparameters, seed=None)
    for policy in policies:
        if (
            type(policy) is not cls
            or dataclasses.replace(policy.hyperparameters, seed=None) != reference
        ):
            raise ValueError("every run must be the same class with the same settings but seed")
        if (policy.obs_dim, policy.act_dim, policy.device) != (
            policies[0].obs_dim,
            policies[0].act_dim,
            policies[0].device,
        ):
            raise ValueError("every run must have the same spaces and device")
    if len({id(p) for p in policies}) != len(policies):
        raise ValueError("a policy appears twice among the runs")
    return BATCHED[cls]


def learn_many(
    policies: Sequence[ImitationPolicy],
    demos: Sequence[Any],
    n_epochs: int | None = None,
    batch_size: int = 1024,
    seeds: Sequence[int | None] | None = None,
    progress_bar: bool = False,
    gradient_steps: int | None = None,
) -> list[list[dict[str, float]]]:
    """Train K policies on their own demos at once; each as ``learn_from_demos`` would.

    Args:
        policies: K policies of one class in :data:`BATCHED` with equal settings but ``seed``.
        demos: K demo sets (Demos or imitation data) with the same number of transitions.
        n_epochs, batch_size, gradient_steps: as in ``learn_from_demos`` (shared by the runs).
        seeds: K training seeds (None entries: that policy's seed, else fresh entropy).
        progress_bar: one tqdm bar for all runs.

    Returns:
        K training logs, as ``learn_from_demos`` returns them (no validation losses).
    """
    batched_cls = _check_runs(policies, demos)
    # everything is checked before any normalizer is fitted
    check_budget(n_epochs, gradient_steps, batch_size)
    seeds = [None] * len(policies) if seeds is None else list(seeds)
    if len(seeds) != len(policies):
        raise ValueError(f"got {len(seeds)} seeds for {len(policies)} policies")
    demos = [as_demos(data) for data in demos]
    for policy, data, seed in zip(policies, demos, seeds, strict=True):
        data.check_spaces(policy.observation_space, policy.action_space)
        if seed is not None:
            policy.training_seed(seed)  # checked only: prepare_training resolves it
    sizes = {len(data) for data in demos}
    if len(sizes) != 1:
        raise ValueError(f"every run needs the same number of transitions, got {sorted(sizes)}")
    prepared = [
        policy.prepare_training(data, None, seed)
        for policy, data, seed in zip(policies, demos, seeds, strict=True)
    ]
    model = batched_cls(policies)
    first = policies[0]
    optimizer = torch.optim.Adam(
        model.parameters(), lr=first.learning_rate, weight_decay=first.weight_decay
    )
    try:
        log = train(
            model,
            model.loss,
            [optimizer],
            StackedBatch.stack([train_data for train_data, _, _ in prepared]),
            n_epochs=n_epochs,
            gradient_steps=gradient_steps,
            batch_size=batch_size,
            seed=[seed for _, _, seed in prepared],
            progress_bar=progress_bar,
            description=f"{type(first).__name__} x{len(policies)}",
        )
    finally:
        model.export()  # also after a divergence (last finite weights) or Ctrl-C
    return [
        [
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
        for k in range(len(policies))
    ]
