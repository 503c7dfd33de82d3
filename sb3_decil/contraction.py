"""Measured contraction: the paper's sensitivity-reduction ratio of a denoiser (Sec. IV, Fig. 2).

For a one-step model ``f`` (x_t -> x_{t+1}) and a denoiser ``d`` ((x_t, y) -> x_{t+1}), the
sensitivities at a data state x_t with next state x_{t+1} are

    S_f(x_t)  = E_eta ||f(x_t + eta) - x_{t+1}||
    S_fd(x_t) = E_eta ||d(x_t + eta, f(x_t + eta)) - x_{t+1}||

and the ratio rho = S_fd / S_f says how much d shrinks what a perturbed input does to f's
prediction: rho < 1 is contraction, rho = 1 is none (d returns f's prediction unchanged).

Two protocols (:data:`PROTOCOLS`):

- ``"paper"`` (the paper's definition): eta ~ N(0, sigma^2 I), ``n_samples`` draws per state,
  rho(x_t) per state, averaged over every given state.
- ``"authors_code"`` (what the authors' ``experiment_bc.py`` computed for Fig. 2): ``n_points``
  random states; eta = r * u with r ~ U(0, sigma) (sigma is the radius) and u uniform on the
  unit sphere (a uniform-radius disk in 2-D); each distance divided by r before averaging;
  rho = mean over points of S_fd / mean over points of S_f (a ratio of means).

f and d see the same perturbations (common random numbers), so d = "return y" gives exactly 1.
:func:`sensitivity_ratio` works on any callables; :func:`decil_sensitivity_ratio` on a trained
:class:`~sb3_decil.policies.decil.DeCIL` and its data.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from sb3_decil.data.demos import Demos
from sb3_decil.errors import is_int
from sb3_decil.policies.decil import DeCIL

PROTOCOLS = ("paper", "authors_code")
"""The protocols :func:`sensitivity_ratio` takes (see the module docstring)."""
StateMap = Callable[[np.ndarray], np.ndarray]
"""A one-step model f, states (N, n) -> predicted next states (N, n)."""
DenoiserMap = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A denoiser d, (states (N, n), predicted next states (N, n)) -> denoised next states (N, n)."""


@dataclass(frozen=True)
class SensitivityRatio:
    """One measurement.

    Attributes:
        ratio: rho (dimensionless; < 1 means d contracts).
        sensitivity_f: mean over the evaluated states of S_f (the data's units; divided by the
            perturbation's radius, so dimensionless, under ``"authors_code"``).
        sensitivity_fd: the same for d(x, f(x)).
        per_state_ratio: (M,) rho(x_t) of each evaluated state (M = N for ``"paper"``,
            ``n_points`` for ``"authors_code"``, whose ``ratio`` is not their mean).
        protocol, sigma: as given.
    """

    ratio: float
    sensitivity_f: float
    sensitivity_fd: float
    per_state_ratio: np.ndarray
    protocol: str
    sigma: float


def _as_states(name: str, value: Any) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"{name} must have shape (N, state_dim), got {array.shape}")
    if len(array) == 0 or array.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {array.shape}): at least one state is needed")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf")
    return array


def _checked_output(name: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{name} must return shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} returned NaN or inf")
    return array


def _perturbations(
    protocol: str, sigma: float, n_samples: int, n_states: int, dim: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(n_samples, n_states, dim) perturbations and (n_samples, n_states) divisors (1, or r)."""
    if protocol == "paper":
        return rng.normal(0.0, sigma, (n_samples, n_states, dim)), np.ones((n_samples, n_states))
    directions = rng.normal(size=(n_samples, n_states, dim))
    directions /= np.linalg.norm(directions, axis=2, keepdims=True)
    radii = rng.uniform(0.0, sigma, (n_samples, n_states))
    return radii[..., None] * directions, radii


def sensitivity_ratio(
    f: StateMap,
    d: DenoiserMap,
    states: np.ndarray,
    next_states: np.ndarray,
    sigma: float,
    *,
    protocol: str = "paper",
    n_samples: int = 20,
    n_points: int = 5,
    seed: int = 0,
) -> SensitivityRatio:
    """The sensitivity-reduction ratio rho of ``d`` over ``f`` on the data (see module doc).

    Args:
        f: states (N, n) -> predicted next states (N, n).
        d: (states (N, n), predicted next states (N, n)) -> denoised next states (N, n); it gets
            the perturbed states as context, as in the paper and the authors' code.
        states, next_states: (N, n) data transitions x_t -> x_{t+1}, in the units of f and d.
        sigma: > 0, the perturbation's scale in the states' units: eta's std (``"paper"``) or
            the radius of the disk (``"authors_code"``).
        protocol: ``"paper"`` (default) or ``"authors_code"``.
        n_samples: perturbations per state (default 20, the authors' value).
        n_points: states drawn without replacement under ``"authors_code"`` (default 5; at most
            N); ``"paper"`` uses every state.
        seed: seeds the perturbations (and the points); the same seed gives the same result.

    Returns:
        :class:`SensitivityRatio` (rho, the mean sensitivities, rho per evaluated state).

    Raises:
        ValueError: a shape mismatch, empty or non-finite data or outputs, sigma <= 0, an
            unknown protocol, n_samples or n_points < 1, a seed that is not an int >= 0,
            or a state where S_f = 0.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if isinstance(sigma, bool) or not isinstance(sigma, numbers.Real):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma!r}")
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma}")
    for name, count in (("n_samples", n_samples), ("n_points", n_points)):
        if not is_int(count) or count < 1:
            raise ValueError(f"{name} must be an int >= 1, got {count!r}")
    if not is_int(seed) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    states = _as_states("states", states)
    next_states = _as_states("next_states", next_states)
    if states.shape != next_states.shape:
        raise ValueError(
            f"states and next_states must have the same shape, got {states.shape} and "
            f"{next_states.shape}"
        )
    rng = np.random.default_rng(seed)
    if protocol == "authors_code":
        chosen = rng.choice(len(states), min(n_points, len(states)), replace=False)
        states, next_states = states[chosen], next_states[chosen]
    perturbations, divisors = _perturbations(protocol, sigma, n_samples, *states.shape, rng)
    error_f = np.empty(divisors.shape)
    error_fd = np.empty(divisors.shape)
    for sample, eta in enumerate(perturbations):
        perturbed = states + eta
        predicted = _checked_output("f", f(perturbed), states.shape)
        denoised = _checked_output("d", d(perturbed, predicted), states.shape)
        error_f[sample] = np.linalg.norm(predicted - next_states, axis=1)
        error_fd[sample] = np.linalg.norm(denoised - next_states, axis=1)
    s_f = (error_f / divisors).mean(axis=0)
    s_fd = (error_fd / divisors).mean(axis=0)
    if not (s_f > 0).all():
        raise ValueError(
            f"S_f = 0 at {int((s_f == 0).sum())} state(s): f maps every perturbation there "
            "exactly onto the next state, so the ratio is undefined"
        )
    per_state = s_fd / s_f
    ratio = per_state.mean() if protocol == "paper" else s_fd.mean() / s_f.mean()
    return SensitivityRatio(
        ratio=float(ratio),
        sensitivity_f=float(s_f.mean()),
        sensitivity_fd=float(s_fd.mean()),
        per_state_ratio=per_state,
        protocol=protocol,
        sigma=float(sigma),
    )


def _normalized(policy: DeCIL, observations: np.ndarray) -> np.ndarray:
    """Raw observations (N, obs_dim) in the policy's normalized units."""
    with torch.no_grad():
        tensor = torch.as_tensor(observations, dtype=torch.float32, device=policy.device)
        return policy.obs_normalizer(tensor).cpu().numpy()


def decil_sensitivity_ratio(
    policy: DeCIL,
    data: Demos | tuple[np.ndarray, np.ndarray],
    sigma: float,
    *,
    units: str = "normalized",
    protocol: str = "paper",
    n_samples: int = 20,
    n_points: int = 5,
    seed: int = 0,
) -> SensitivityRatio:
    """:func:`~sb3_decil.contraction.sensitivity_ratio` of a trained DeCIL's denoiser over its
    dynamics model f.

    Args:
        policy: a trained :class:`~sb3_decil.policies.decil.DeCIL` (either variant; the joint
            variant's d gets f's action, as at run time).
        data: Demos, or (states, next_states) arrays (N, obs_dim) in raw observation units.
        sigma: the perturbation's scale (see :func:`sensitivity_ratio`) in ``units``.
        units: ``"normalized"`` (default; the networks' units, where 1 is a dim's demo std
            under ``"standard"`` normalization) or ``"raw"`` (observation units). States,
            perturbations and distances are all taken in these units.
        protocol, n_samples, n_points, seed: as in :func:`sensitivity_ratio`.

    Raises:
        TypeError: ``policy`` is not a DeCIL, or ``data`` neither Demos nor a pair.
            RuntimeError: it is not trained. ValueError: as :func:`sensitivity_ratio`, data
            whose width is not ``obs_dim``, or unknown units.
    """
    if not isinstance(policy, DeCIL):
        raise TypeError(f"policy must be a DeCIL, got {type(policy).__name__}")
    if not policy.is_fitted:
        raise RuntimeError("the DeCIL is not trained yet: call learn_from_demos first")
    if isinstance(data, Demos):
        states, next_states = data.observations, data.next_observations
    elif isinstance(data, tuple | list) and len(data) == 2:
        states, next_states = data
    else:
        raise TypeError(
            f"data must be Demos or a (states, next_states) pair of arrays, got "
            f"{type(data).__name__}"
        )
    states = _as_states("states", states)
    next_states = _as_states("next_states", next_states)
    for name, array in (("states", states), ("next_states", next_states)):
        if array.shape[1] != policy.obs_dim:
            raise ValueError(
                f"{name} must have {policy.obs_dim} columns (the policy's obs_dim), got "
                f"{array.shape[1]}"
            )
    f, d = policy.next_state_maps(units)
    if units == "normalized":
        states, next_states = _normalized(policy, states), _normalized(policy, next_states)
    return sensitivity_ratio(
        f,
        d,
        states,
        next_states,
        sigma,
        protocol=protocol,
        n_samples=n_samples,
        n_points=n_points,
        seed=seed,
    )
