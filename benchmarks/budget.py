"""Return vs gradient steps on MetaWorld (issue 16's budget question), resumable.

One cell trains one method on one task and seed to its full budget (the paper's 1500 epochs,
the study's 4500 for DiffusionPolicy-3x) and evaluates the weights at each checkpoint of
``CHECKPOINT_EPOCHS`` on the way, clean and under Gaussian noise on observations and actions
(``NOISY_FRACTION`` x each dim's demo std). No method here has a learning-rate schedule or
weight averaging, so the weights at epoch ``e`` are those of a run trained for ``e`` epochs
(``tests/benchmarks/test_budget.py`` checks this). Setup: :mod:`benchmarks.metaworld_setup`
(8 train demos, 4000 transitions, batch 1024: 4 gradient steps per epoch).

    python -m benchmarks.budget run [--methods ...] [--seeds 3] [--workers 2]
    python -m benchmarks.budget run --quick --out /tmp/budget    # smoke (~1 min)
    python -m benchmarks.budget report

Results: ``benchmarks/results/budget.md`` (+ ``.csv``, ``.png``); cells under
``benchmarks/results/budget/cells/``.
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    DATA_DIR,
    RESULTS,
    Cell,
    RunCell,
    legacy_lines,
    load_cells,
    report_dir,
    run_study,
    study_parser,
)
from benchmarks.metaworld_setup import METHODS as METAWORLD_METHODS
from benchmarks.metaworld_setup import TASKS, VARIANTS, evaluate, prepare_cell, train
from benchmarks.report import Curve, md_head, md_row, plot_curves

DEFAULT_OUT = RESULTS / "budget"
METHODS = ("BC", "DeCIL", "NoisyBC", "DiffusionPolicy-3x")
FULL_EPOCHS = 1500
"""The paper's budget (the package default's 6000 gradient steps on 4000 transitions)."""
CHECKPOINT_EPOCHS = (94, 188, 375, 750, 1500, 3000, 4500)
"""Where a cell is evaluated: 1/16 ... 1 of the paper's budget, then 2x and 3x for the
methods whose variant trains longer."""
QUICK_EPOCHS = (5, 10)
NOISY_FRACTION = 0.3
EVALUATIONS = ("clean", f"gaussian {NOISY_FRACTION:g}")
Evaluate = Callable[[int], dict[str, Any]]


def checkpoints(method: str, quick: bool) -> tuple[int, ...]:
    """The epochs at which ``method``'s cells are evaluated; the last is its full budget."""
    if quick:
        return QUICK_EPOCHS
    budget = FULL_EPOCHS * VARIANTS[method].epoch_factor
    return tuple(epoch for epoch in CHECKPOINT_EPOCHS if epoch <= budget)


def train_with_checkpoints(
    policy: Any, demos: Any, epochs: Sequence[int], evaluate_at: Evaluate
) -> tuple[list[dict[str, Any]], float]:
    """Train ``policy`` for ``max(epochs)`` epochs, calling ``evaluate_at(steps)`` after each
    epoch of ``epochs``. Returns (one ``{"epoch", "steps", **evaluate_at(steps)}`` per
    checkpoint, training wall seconds including the evaluations)."""
    wanted = set(epochs)
    results: list[dict[str, Any]] = []

    def at_epoch_end(entry: dict[str, Any]) -> None:
        if entry["epoch"] in wanted:
            steps = int(entry["steps"])
            results.append({"epoch": entry["epoch"], "steps": steps, **evaluate_at(steps)})

    _, seconds = train(policy, demos, max(epochs), callback=at_epoch_end)
    return results, seconds


def run_cell(cell: Cell, quick: bool, data_dir: Path) -> dict[str, Any]:
    """Train ``cell`` and evaluate it at each of its :func:`checkpoints` (``quick``: 3 demos,
    epochs 5 and 10, 2 episodes)."""
    n_episodes = 2 if quick else 20
    demos, _, policy = prepare_cell(cell, quick, data_dir)
    scale = {"obs_std": demos.observations.std(axis=0), "act_std": demos.actions.std(axis=0)}

    def evaluate_at(steps: int) -> dict[str, Any]:
        clean = evaluate(policy, cell, (0.0,), n_episodes)[0]
        noisy = evaluate(
            policy,
            cell,
            (NOISY_FRACTION,),
            n_episodes,
            obs_mode="gaussian",
            act_mode="gaussian",
            **scale,
        )[0]
        return {EVALUATIONS[0]: asdict(clean), EVALUATIONS[1]: asdict(noisy)}

    results, seconds = train_with_checkpoints(
        policy, demos, checkpoints(cell.method, quick), evaluate_at
    )
    return {"cell": asdict(cell), "train_seconds": seconds, "checkpoints": results}


def plan(tasks: Sequence[str], methods: Sequence[str], seeds: int) -> list[Cell]:
    """Seed-major, so a partial run already covers every task and method once."""
    return [
        Cell(task, method, "standard", seed)
        for seed in range(seeds)
        for task in tasks
        for method in methods
    ]


def _job(args: argparse.Namespace) -> tuple[list[Cell], RunCell]:
    tasks = TASKS[:1] if args.quick else tuple(args.tasks)
    methods = ("BC",) if args.quick else tuple(args.methods)
    cells = plan(tasks, methods, 1 if args.quick else args.seeds)
    return cells, functools.partial(run_cell, quick=args.quick, data_dir=args.data_dir)


# ---------------------------------------------------------------------- report
Point = tuple[float, float, int]
"""(mean over seeds of the cells' mean return, its SE from the episode SEMs, seeds)."""


def points(cells: Sequence[dict[str, Any]]) -> dict[tuple[str, str, str, int], Point]:
    """(task, method, evaluation, steps) -> :data:`Point` over the seeds of ``cells``."""
    groups: dict[tuple[str, str, str, int], list[dict[str, Any]]] = {}
    for cell in cells:
        task, method = cell["cell"]["task"], cell["cell"]["method"]
        for checkpoint in cell["checkpoints"]:
            for evaluation in EVALUATIONS:
                key = (task, method, evaluation, checkpoint["steps"])
                groups.setdefault(key, []).append(checkpoint[evaluation])
    return {
        key: (
            float(np.mean([row["mean_return"] for row in rows])),
            math.sqrt(sum(row["sem_return"] ** 2 for row in rows)) / len(rows),
            len(rows),
        )
        for key, rows in groups.items()
    }


def smallest_sufficient(curve: dict[int, Point], full_steps: int | None = None) -> int | None:
    """The fewest steps whose mean return is at most one SE (of the difference) below the
    return at ``full_steps`` (default: the curve's last point, the method's full budget); None
    without that point."""
    full_steps = max(curve, default=None) if full_steps is None else full_steps
    if full_steps not in curve:
        return None
    full_mean, full_se, _ = curve[full_steps]
    for steps in sorted(curve):
        mean, se, _ = curve[steps]
        if mean >= full_mean - math.hypot(se, full_se):
            return steps
    return full_steps


def summary_lines(
    table: dict[tuple[str, str, str, int], Point], tasks: list[str], methods: list[str]
) -> list[str]:
    """Per method: the fewest steps that reach its full budget's clean return (within one SE)
    on each task, and the most of those: a budget that is enough on every task measured."""
    lines = ["## Summary (clean return)", ""]
    lines += md_head("method", "sufficient steps per task", "on every task measured")
    for method in methods:
        found, budgets = {}, set()
        for task in tasks:
            curve = {k[3]: v for k, v in table.items() if k[:3] == (task, method, "clean")}
            if curve:
                found[task] = smallest_sufficient(curve)
                budgets.add(max(curve))
        if found:
            per_task = ", ".join(f"{task} {steps}" for task, steps in found.items())
            full = "/".join(str(b) for b in sorted(budgets))
            lines.append(md_row(method, per_task, f"{max(found.values())} of {full}"))
    return lines + [""]


def write_report(out: Path) -> Path:
    """budget.md/.csv/.png from the cells in ``out/cells`` (``run_study`` calls it once there
    are some); into ``benchmarks/results/`` for the default ``out``, else into ``out``. Returns
    budget.md's path."""
    folder = report_dir(out, DEFAULT_OUT)
    cells = load_cells(out / "cells")
    table = points(cells)
    tasks = [t for t in (*TASKS, *sorted({k[0] for k in table})) if any(k[0] == t for k in table)]
    tasks = list(dict.fromkeys(tasks))
    methods = [m for m in METHODS if any(k[1] == m for k in table)]
    methods += sorted({k[1] for k in table} - set(methods))
    all_steps = sorted({k[3] for k in table})
    lines = [
        "# Return vs training budget (MetaWorld)",
        "",
        "Generated by `python -m benchmarks.budget report` from the cells in `budget/cells/` "
        "(`python -m benchmarks.budget run --workers 2`). One training run per method, task "
        "and seed, evaluated at each checkpoint on 20 episodes (from the seed of the noise "
        "study), clean and under Gaussian noise of "
        f"{NOISY_FRACTION:g} x each dim's demo std on observations and actions. Entry: mean "
        "return over seeds ± its SE (from the episode SEMs), then (seeds). 4 gradient steps "
        "per epoch; the paper's budget is 6000 steps (DiffusionPolicy-3x: 18000). **bold**: the "
        "fewest steps within one SE (of the difference) of the return at the method's full "
        "budget.",
        "",
    ]
    lines += legacy_lines(cells)
    lines += summary_lines(table, tasks, methods)
    for evaluation in EVALUATIONS:
        for task in tasks:
            lines += [f"## {task}, {evaluation}", ""]
            lines += md_head("method", *(f"{s} steps" for s in all_steps))
            for method in methods:
                curve = {k[3]: v for k, v in table.items() if k[:3] == (task, method, evaluation)}
                if not curve:
                    continue
                best = smallest_sufficient(curve)
                row = []
                for steps in all_steps:
                    if steps not in curve:
                        row.append("–")
                        continue
                    mean, se, n = curve[steps]
                    text = f"{mean:.0f} ± {se:.0f} ({n})"
                    row.append(f"**{text}**" if steps == best else text)
                lines.append(md_row(method, *row))
            lines.append("")
    times: dict[str, list[float]] = {}
    for cell in cells:
        times.setdefault(cell["cell"]["method"], []).append(cell["train_seconds"])
    lines += ["## Training time per run, evaluations included (1 CPU thread)", ""]
    lines += [
        f"- {m}: {np.mean(t):.0f} s mean over {len(t)} runs" for m, t in sorted(times.items())
    ]
    (folder / "budget.md").write_text("\n".join(lines) + "\n")
    csv = ["task,method,evaluation,steps,mean_return,se,n_seeds"]
    csv += [
        f"{t},{m},{e},{s},{v[0]:.6g},{v[1]:.6g},{v[2]}" for (t, m, e, s), v in sorted(table.items())
    ]
    (folder / "budget.csv").write_text("\n".join(csv) + "\n")
    _plot(table, tasks, methods, folder / "budget.png")
    return folder / "budget.md"


def _plot(table: dict, tasks: list[str], methods: list[str], path: Path) -> None:
    """One PNG per task would be many: the clean curves of every task in one plot."""
    curves = []
    for task, style in zip(tasks, ("-", "--", ":", "-."), strict=False):
        for method in methods:
            curve = sorted((k[3], v) for k, v in table.items() if k[:3] == (task, method, "clean"))
            if curve:
                x, y, err = zip(*((s, v[0], v[1]) for s, v in curve), strict=True)
                curves.append(Curve(f"{method}, {task}", style, x, y, err))
    plot_curves(path, curves, "clean return vs gradient steps", "gradient steps", "return")


def main() -> None:
    parser, run = study_parser("budget", __doc__, DEFAULT_OUT, "1 task, BC, 1 seed, 10 epochs")
    run.add_argument("--data-dir", type=Path, default=DATA_DIR)
    run.add_argument("--tasks", nargs="*", default=list(TASKS), choices=TASKS)
    run.add_argument("--methods", nargs="*", default=list(METHODS), choices=METAWORLD_METHODS)
    run_study(parser, _job, write_report)


if __name__ == "__main__":
    main()
