"""Stable-BC (Mehta et al. 2024): BC plus a penalty on unstable Jacobian eigenvalues.

Two forms:

- ``dynamics="none"`` (model-free, the authors' Intersection code): with J = d pi(x) / d x,
  the block of J on the observation dims the action drives (``controlled_dims``) should have
  eigenvalues with negative real part (the controlled state is pulled back), and the block on
  the other dims should be small (little coupling)::

      loss = MSE(pi(x), a) + eigen_weight * mean_b sum_i ReLU(Re eig(J_b[:, controlled]))
                           + coupling_weight * mean_b ||J_b[:, other]||_F

  The authors *sum* the eigen term over the batch, which ties its weight to the batch size;
  we take the batch mean (so the authors' 10.0 at their batch of 20 is about our 200).
- ``dynamics="learned"`` (our design; the authors' code has none for MetaWorld): a model
  f(x, a) of the state increment x_{t+1} - x_t is trained with the policy (MSE on next_obs),
  and the penalty is ``eigen_weight * mean_b sum_i ReLU(Re eig(d f(x, pi(x)) / d x))`` on the
  full obs_dim x obs_dim closed loop, or with ``controlled_dims`` on its square block on those
  dims (e.g. MetaWorld's hand xyz and gripper, dims 0-3). f models the increment, the
  discrete analogue of the quadrotor's x_dot, because the Jacobian of x_{t+1} itself has
  eigenvalues near 1 for any smooth system and the penalty would fight the data. The
  penalty's gradient reaches only the policy: f's weights enter it detached, so f cannot
  satisfy it by distorting the model. On the full closed loop the penalty also asks the
  policy to stabilize dims it cannot move (objects, goals, padded dims, whose modelled
  increment is arbitrary off the data), which it can only try with large gains; the block on
  the dims the action drives avoids that and costs len(controlled_dims) instead of obs_dim
  backward passes per Jacobian.

Jacobians are in normalized units, computed batched with ``torch.func.vmap(jacrev(...))`` and
differentiable w.r.t. the weights; ``torch.linalg.eigvals`` is differentiable too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.func import functional_call, jacrev, vmap

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.errors import HyperparameterError
from sb3_decil.nn import SkipSumMLP
from sb3_decil.policies.bc import BC
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter

DYNAMICS = ("none", "learned")


def batched_jacobian(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Jacobians of a row-wise map ``fn`` (B, n) -> (B, m) at every row of ``x``: (B, m, n)."""
    return vmap(jacrev(lambda row: fn(row.unsqueeze(0)).squeeze(0)))(x)


def _positive_real_sum(eigenvalues: torch.Tensor) -> torch.Tensor:
    return torch.relu(eigenvalues.real).sum(dim=-1)


def positive_eigen_mass(jacobian: torch.Tensor) -> torch.Tensor:
    """``sum_i ReLU(Re eig(J_b))`` of square matrices (B, n, n) -> (B,).

    The eigenvalues' gradient solves with J_b's eigenvector matrix, which is singular for a
    defective J_b (a repeated eigenvalue with one eigenvector, e.g. [[0, 1], [-1, 2]]; a ReLU
    network's piecewise-linear Jacobian can be exactly that): such a row keeps its value but
    gets no gradient, instead of the backward pass failing."""
    values, vectors = torch.linalg.eig(jacobian)
    invertible = torch.linalg.inv_ex(vectors.detach()).info == 0
    if bool(invertible.all()):
        return _positive_real_sum(values)
    rows = _positive_real_sum(torch.linalg.eigvals(jacobian[invertible]))
    return _positive_real_sum(values.detach()).index_put((invertible,), rows)


@dataclass(frozen=True)
class StableBCHyperparameters(Hyperparameters):
    """The shared settings, plus:

    Attributes:
        controlled_dims: observation dims the action drives. Model-free form: exactly
            act_dim of them (on Intersection ``[0, 1]``, the robot's xy); default every dim,
            which requires act_dim == obs_dim. Learned form: any number of dims, whose block
            of the closed-loop Jacobian is penalized; default the full Jacobian.
        eigen_weight: weight of the positive-eigenvalue term: the authors' number, 10.0, but
            on our batch mean it is about 20x weaker than their batch sum at batch 20
            (module docstring).
        coupling_weight: weight of the Frobenius norm on the other dims (the authors' 0.1);
            model-free form only (the learned form has no "other" dims).
        dynamics: ``"none"`` (model-free) or ``"learned"`` (module docstring).
        penalty_rows: evaluate the Jacobian penalty on only the first ``penalty_rows`` rows of
            each batch (a uniform subsample: training batches are shuffled); None: all rows.
    """

    controlled_dims: tuple[int, ...] | None = hyperparameter(None, low=0)
    eigen_weight: float = hyperparameter(10.0, low=0.0)
    coupling_weight: float = hyperparameter(0.1, low=0.0)
    dynamics: str = hyperparameter("none", choices=DYNAMICS)
    penalty_rows: int | None = hyperparameter(None, low=1)


class StableBC(BC):
    """BC whose closed-loop Jacobian is pushed towards stability (module docstring);
    hyperparameters in :class:`~sb3_decil.policies.stable_bc.StableBCHyperparameters`."""

    Hyperparameters = StableBCHyperparameters
    # the settings' types, for the attributes that read them
    controlled_dims: tuple[int, ...] | None
    eigen_weight: float
    coupling_weight: float
    dynamics: str
    penalty_rows: int | None

    def _build(self) -> None:
        super()._build()
        dims = None if self.controlled_dims is None else list(self.controlled_dims)
        if self.dynamics == "learned":
            self.dynamics_model = SkipSumMLP(
                self.obs_dim + self.act_dim, self.obs_dim, self.hidden_dim, self.n_layers
            )
            if dims is not None:
                self._check_dims(dims)
            self._controlled = dims
            return
        if dims is None:
            if self.act_dim != self.obs_dim:
                raise HyperparameterError(
                    f"StableBC needs controlled_dims: the {self.act_dim} observation dims the "
                    f"{self.act_dim}-d action drives (the eigenvalue term needs a square "
                    f"block of d action / d obs), e.g. controlled_dims={list(range(self.act_dim))}"
                    f"; the default (all dims) only works when act_dim == obs_dim "
                    f"(here {self.act_dim} != {self.obs_dim}). Or use dynamics='learned'."
                )
            dims = list(range(self.obs_dim))
        if len(dims) != self.act_dim or len(set(dims)) != len(dims):
            raise HyperparameterError(
                f"controlled_dims must be {self.act_dim} distinct dims (one per action dim), "
                f"got {dims}"
            )
        self._check_dims(dims)
        self._controlled = dims
        self._other = [d for d in range(self.obs_dim) if d not in dims]

    def _check_dims(self, dims: list[int]) -> None:
        if not dims or len(set(dims)) != len(dims):
            raise HyperparameterError(f"controlled_dims must be distinct dims, got {dims}")
        if not all(0 <= d < self.obs_dim for d in dims):
            raise HyperparameterError(
                f"controlled_dims must lie in [0, {self.obs_dim}), got {dims}"
            )

    def _closed_loop_increment(self, obs: torch.Tensor) -> torch.Tensor:
        """f(x, pi(x)) on the penalized dims (all, or ``controlled_dims``), with f's weights
        detached: the penalty trains only the policy."""
        params = {k: v.detach() for k, v in self.dynamics_model.named_parameters()}
        increment = functional_call(
            self.dynamics_model, params, (torch.cat([obs, self.actor(obs)], 1),)
        )
        return increment if self._controlled is None else increment[:, self._controlled]

    def stability_penalty(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """The penalty terms at normalized observations (B, obs_dim), each a batch mean."""
        if self.dynamics == "learned":
            jacobian = batched_jacobian(self._closed_loop_increment, obs)
            if self._controlled is not None:
                jacobian = jacobian[:, :, self._controlled]
            return {"eigen_penalty": positive_eigen_mass(jacobian).mean()}
        jacobian = batched_jacobian(self.actor, obs)
        terms = {"eigen_penalty": positive_eigen_mass(jacobian[:, :, self._controlled]).mean()}
        if self._other:
            coupling = torch.linalg.matrix_norm(jacobian[:, :, self._other])
            terms["coupling_penalty"] = coupling.mean()
        return terms

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        obs = batch.obs
        bc_loss = F.mse_loss(self.actor(obs), batch.act)
        parts = {"bc_loss": bc_loss, **self.stability_penalty(obs[: self.penalty_rows])}
        loss = bc_loss + self.eigen_weight * parts["eigen_penalty"]
        if "coupling_penalty" in parts:
            loss = loss + self.coupling_weight * parts["coupling_penalty"]
        if self.dynamics == "learned":
            predicted = obs + self.dynamics_model(torch.cat([obs, batch.act], dim=1))
            parts["dynamics_loss"] = batch.next_state_mse(predicted)
            loss = loss + parts["dynamics_loss"]
        return loss, {"loss": loss, **parts}
