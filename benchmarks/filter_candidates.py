"""Candidates for DeCIL's filter mode, measured on Intersection under sensor noise.

Each cell is one seed: it trains DeCIL as the README's sensor-noise setting (``inference=
"filter", context_noise_std=0.2``) on 10 Intersection demos once, derives every candidate from
that one training, and evaluates each on the sensor block of :mod:`benchmarks.robustness` (the
same 200 seeded episodes per level), so candidates are paired within a seed. The candidates and
the reason to try each:

- ``filter``: the trained filter as it is, x_hat_t = d_state(x_hat_{t-1}, o_t) (the reference).
- ``unrolled``: the filter fine-tuned through its own recursion, on 8-step demo windows seen
  through Gaussian noise of a random level (log-uniform in 0.05-4 x each dim's demo std, 15 %
  clean windows): at run time d's context is its own last estimate, whose error is not the
  i.i.d. context noise it was trained with.
- ``gate``: a learned per-dim gate between f's prediction and d's update, x_hat_t = p + g *
  (d_state(x_hat_{t-1}, o_t) - p) with p = f(x_hat_{t-1}) and g = sigmoid(w), w fitted on the
  same windows with every network weight frozen: lean on the model in the dims whose sensor is
  noisier than d was trained for.
- ``iterate2``: a second correction each step, d_state(x_hat_{t-1}, d_state(x_hat_{t-1}, o_t)):
  d was trained on noise far smaller than the test levels, so one pass leaves some of it.

The executed action is not a candidate here. Under sensor noise alone the executed action is the
policy's own output pi(x_hat_{t-1}), a function of d's context x_hat_{t-1}. d was trained on
transitions driven by the expert's action at its context, which pi imitates, so the executed
action tells d only pi's imitation error.
Under actuator noise only the command is known, not the executed action.

    python -m benchmarks.filter_candidates run [--seeds 3] [--workers 2]
    python -m benchmarks.filter_candidates run --quick --out /tmp/candidates   # smoke (~1 min)
    python -m benchmarks.filter_candidates report

Results: ``benchmarks/results/filter_candidates.md`` (+ CSV); cells under
``benchmarks/results/filter_candidates/cells/``.
"""

from __future__ import annotations

import argparse
import copy
import functools
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import (
    RESULTS,
    Cell,
    RunCell,
    legacy_lines,
    load_cells,
    run_study,
    study_parser,
)
from benchmarks.report import md_head, md_row
from benchmarks.robustness import (
    INTERSECTION,
    VARIANTS,
    demos_and_expert,
    evaluate_blocks,
    task_spaces,
)
from sb3_decil import DeCIL, Demos

DEFAULT_OUT = RESULTS / "filter_candidates"
CANDIDATES = ("filter", "unrolled", "gate", "iterate2")
WINDOW = 8
"""Steps of each demo window the filter is unrolled over."""
NOISE_RANGE = (0.05, 4.0)
"""Log-uniform range of a window's noise level, x each dim's demo std (the test levels' range)."""
CLEAN_FRACTION = 0.15
"""Share of windows seen without noise."""
TUNING_STEPS = 1500
"""Adam steps (64 windows each) of the unrolled fine-tuning and of the gate fit."""
LEARNING_RATES = {"unrolled": 1e-4, "gate": 1e-2}
"""Adam's step size: the networks' fine-tuning rate, and a larger one for the gate's obs_dim
logits (at 1e-4 they would move by at most ~0.15 in 1500 steps)."""

GATE_START = 4.0
"""The gate's starting logit (g = 0.98: close to the plain filter)."""

FilterStep = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _with_filter_step(
    policy: DeCIL, step: Callable[[DeCIL, torch.Tensor, torch.Tensor], torch.Tensor]
) -> DeCIL:
    """A copy of ``policy`` whose filter update is ``step(policy, x_hat_prev, o)`` (normalized)."""
    variant = copy.deepcopy(policy)
    variant.filter_step = types.MethodType(step, variant)
    return variant


def _iterate2(policy: DeCIL, estimate: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    return DeCIL.filter_step(policy, estimate, DeCIL.filter_step(policy, estimate, obs))


def _gated(
    gate_logits: torch.Tensor,
) -> Callable[[DeCIL, torch.Tensor, torch.Tensor], torch.Tensor]:
    """The gated filter update with per-dim logits ``gate_logits`` (obs_dim,)."""

    def step(policy: DeCIL, estimate: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        prediction = policy.dynamics(estimate)[:, -policy.obs_dim :]
        update = DeCIL.filter_step(policy, estimate, obs)
        return prediction + torch.sigmoid(gate_logits) * (update - prediction)

    return step


def _unrolled_loss(
    policy: DeCIL,
    step: FilterStep,
    states: torch.Tensor,
    actions: torch.Tensor,
    noisy: torch.Tensor,
) -> torch.Tensor:
    """Mean over a window's steps of the estimate's and the action's MSE (normalized units), the
    filter started at the first noisy observation as at run time; inputs (B, WINDOW, dim) raw."""
    clean = policy.obs_normalizer(states)
    target_actions = policy.action_normalizer(actions)
    observed = policy.obs_normalizer(noisy)
    estimate, loss = observed[:, 0], torch.zeros(())
    for t in range(states.shape[1]):
        if t > 0:
            estimate = step(estimate, observed[:, t])
        state_error = (estimate - clean[:, t]).square().mean()
        action_error = (policy._act(estimate) - target_actions[:, t]).square().mean()
        loss = loss + 0.5 * state_error + 0.5 * action_error
    return loss / states.shape[1]


def _tune(
    policy: DeCIL, step: FilterStep, parameters: list[torch.Tensor], lr: float, demos: Demos,
    steps: int, seed: int,
) -> None:  # fmt: skip
    """Adam (step size ``lr``) on ``parameters`` through the unrolled filter, on random demo
    windows."""
    episode = demos.episode_index
    starts = np.flatnonzero(episode[: len(episode) - WINDOW + 1] == episode[WINDOW - 1 :])
    states = torch.as_tensor(demos.observations, dtype=torch.float32)
    actions = torch.as_tensor(demos.actions, dtype=torch.float32)
    spread = torch.as_tensor(demos.states().std(axis=0), dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(parameters, lr=lr)
    low, high = np.log(NOISE_RANGE[0]), np.log(NOISE_RANGE[1])
    for _ in range(steps):
        pick = torch.randint(len(starts), (64,), generator=generator)
        rows = torch.as_tensor(starts)[pick][:, None] + torch.arange(WINDOW)
        level = torch.empty(64, 1, 1).uniform_(low, high, generator=generator).exp()
        level = level * (torch.rand(64, 1, 1, generator=generator) >= CLEAN_FRACTION)
        window = states[rows]
        noisy = window + level * spread * torch.randn(window.shape, generator=generator)
        loss = _unrolled_loss(policy, step, window, actions[rows], noisy)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def candidates(base: DeCIL, demos: Demos, steps: int, seed: int) -> dict[str, DeCIL]:
    """Every candidate of :data:`CANDIDATES`, derived from the trained filter ``base``."""
    unrolled = copy.deepcopy(base)
    unrolled.train(True)
    networks = list(unrolled.parameters())
    _tune(unrolled, unrolled.filter_step, networks, LEARNING_RATES["unrolled"], demos, steps, seed)
    unrolled.train(False)
    gate_logits = torch.full((base.obs_dim,), GATE_START, requires_grad=True)
    frozen = copy.deepcopy(base).requires_grad_(False)
    gated = functools.partial(_gated(gate_logits), frozen)
    _tune(frozen, gated, [gate_logits], LEARNING_RATES["gate"], demos, steps, seed)
    return {
        "filter": base,
        "unrolled": unrolled,
        "gate": _with_filter_step(base, _gated(gate_logits.detach())),
        "iterate2": _with_filter_step(base, _iterate2),
    }


def run_cell(cell: Cell, quick: bool = False) -> dict[str, Any]:
    """Train the robustness study's DeCIL-filter on the seed's demos, derive the candidates,
    evaluate each on the study's sensor block."""
    demos, _ = demos_and_expert(INTERSECTION, cell.seed, quick)
    base = VARIANTS[cell.method].build(cell, *task_spaces(INTERSECTION), seed=cell.seed)
    start = time.perf_counter()
    base.learn_from_demos(demos, n_epochs=20 if quick else None)
    with torch.enable_grad():
        variants = candidates(base, demos, 20 if quick else TUNING_STEPS, cell.seed)
    train_seconds = time.perf_counter() - start
    evaluations = {
        name: evaluate_blocks(policy, cell, demos, quick, blocks=("sensor",))["sensor"]
        for name, policy in variants.items()
    }
    return {"cell": cell.__dict__, "train_seconds": train_seconds, "evaluations": evaluations}


def plan(seeds: int) -> list[Cell]:
    return [Cell(INTERSECTION, "DeCIL-filter", "standard", seed) for seed in range(seeds)]


# ---------------------------------------------------------------------- report
def _mean_sem(values: np.ndarray) -> str:
    if len(values) < 2:
        return f"{values.mean():+.2f}"
    return f"{values.mean():+.2f} ± {values.std(ddof=1) / np.sqrt(len(values)):.2f}"


def _verdict(name: str, difference: np.ndarray, levels: list[float]) -> str:
    """Where ``name`` beats or loses to the filter by more than 2 SEM over seeds."""
    if len(difference) < 2:
        return f"- {name}: one seed, no verdict"
    mean = difference.mean(axis=0)
    sem = difference.std(axis=0, ddof=1) / np.sqrt(len(difference))
    better = [f"{x:g}" for x, m, e in zip(levels, mean, sem, strict=True) if m > 2 * e]
    worse = [f"{x:g}" for x, m, e in zip(levels, mean, sem, strict=True) if m < -2 * e]
    return (
        f"- {name}: better than the filter by > 2 SEM at k = {', '.join(better) or 'none'}; "
        f"worse at k = {', '.join(worse) or 'none'}"
    )


def write_report(out: Path) -> Path:
    cells = sorted(load_cells(out / "cells"), key=lambda c: c["cell"]["seed"])
    rows = cells[0]["evaluations"]["filter"] if cells else []
    levels, n_episodes = [row["level"] for row in rows], rows[0]["n_episodes"] if rows else 0

    def returns(name: str) -> np.ndarray:  # (seeds, levels)
        return np.array([[r["mean_return"] for r in c["evaluations"][name]] for c in cells])

    lines = [
        "# DeCIL filter candidates (Intersection, sensor noise)",
        "",
        "Generated by `python -m benchmarks.filter_candidates report` from the cells under",
        "`benchmarks/results/filter_candidates/cells/`; the candidates and why each is tried are",
        f"in the module's docstring. Sensor noise: k x each dim's demo std, {n_episodes} episodes",
        f"per level, {len(cells)} seed(s); every candidate comes from the same trained filter.",
        "",
        *legacy_lines(cells),
        "## Return (mean over seeds ± SEM over seeds)",
        "",
        *md_head("candidate", *(f"k = {x:g}" for x in levels)),
    ]
    csv = ["candidate,level,mean_return,minus_filter_mean,n_seeds"]
    for name in CANDIDATES:
        values = returns(name)
        lines.append(
            md_row(name, *(_mean_sem(values[:, j]).lstrip("+") for j in range(len(levels))))
        )
    lines += ["", "## Paired against the filter (candidate − filter, mean ± SEM over seeds)", ""]
    lines += md_head("candidate", *(f"k = {x:g}" for x in levels))
    for name in CANDIDATES:
        values, difference = returns(name), returns(name) - returns("filter")
        if name != "filter":
            lines.append(md_row(name, *(_mean_sem(difference[:, j]) for j in range(len(levels)))))
        for j, level in enumerate(levels):
            csv.append(
                f"{name},{level:g},{values[:, j].mean():.4f},{difference[:, j].mean():.4f},"
                f"{len(values)}"
            )
    lines += ["", "## Verdict", ""]
    for name in CANDIDATES[1:]:
        lines.append(_verdict(name, returns(name) - returns("filter"), levels))
    out.mkdir(parents=True, exist_ok=True)
    (out.parent / "filter_candidates.md").write_text("\n".join(lines) + "\n")
    (out.parent / "filter_candidates.csv").write_text("\n".join(csv) + "\n")
    return out.parent / "filter_candidates.md"


def _job(args: argparse.Namespace) -> tuple[list[Cell], RunCell]:
    return plan(1 if args.quick else args.seeds), functools.partial(run_cell, quick=args.quick)


def main() -> None:
    parser, _ = study_parser(
        "filter_candidates", __doc__, DEFAULT_OUT, "3 demos, 20 epochs, 2 levels"
    )
    run_study(parser, _job, write_report)


if __name__ == "__main__":
    main()
