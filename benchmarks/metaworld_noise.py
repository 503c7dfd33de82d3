"""DeCIL vs BC (and the baselines) on MetaWorld under observation + action noise, resumable.

Trains each (task, method, normalization, seed) cell once, evaluates its final weights (no
checkpoint selection on the test env) at every noise level, and stores the cell as JSON under
``--out``/cells (:func:`benchmarks.common.run_cells`). ``report`` turns the cells into
``metaworld_noise.md`` + ``.csv`` + one PNG per task.

    python -m benchmarks.metaworld_noise run [--workers 2]      # the full study (hours)
    python -m benchmarks.metaworld_noise run --quick --out /tmp/metaworld_noise  # smoke (< 1 min)
    python -m benchmarks.metaworld_noise report

Protocol (:mod:`benchmarks.metaworld_setup`): the paper's hyperparameters (batch 1024, 1500
epochs; DeCIL sigma 0.005 and w per task, non-residual denoiser); noise ``mode="mix"`` on
observations and actions with the same level; 30 episodes of 500 steps per cell and level;
3 seeds.
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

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
from benchmarks.metaworld_setup import (
    METHODS,
    NORMALIZATIONS,
    PAPER_LEVELS,
    PAPER_TABLE,
    SIGMA_VARIANT,
    TASKS,
    VARIANTS,
    evaluate,
    prepare_cell,
    train,
)
from benchmarks.report import (
    Series,
    Table,
    aggregate,
    csv_lines,
    labels,
    md_head,
    md_row,
    mean_at,
    notes_lines,
    plot_curves,
    series_curve,
    series_row,
)
from sb3_decil.envs.metaworld import MT50_TASKS

DEFAULT_OUT = RESULTS / "metaworld_noise"
EXTENDED_LEVELS = PAPER_LEVELS + (3e-3, 1e-2, 3e-2, 1e-1, 3e-1)
GAUSSIAN_FRACTIONS = (0.03, 0.1, 0.3, 1.0)
"""Gaussian noise std as a fraction of each dim's std in the training demos."""
SIGMA_SWEEP = (0.005, 0.02, 0.05, 0.1, 0.2, 0.5)
SIGMA_LEVELS = (0.0, 1e-2, 3e-2, 1e-1)


def plan(
    tasks: tuple[str, ...],
    seeds: tuple[int, ...],
    sigma_sweep: bool,
    methods: tuple[str, ...] = ("BC", "DeCIL"),
    normalizations: tuple[str, ...] = tuple(NORMALIZATIONS),
) -> list[Cell]:
    """All cells of the study: the first seed of the main table, the sigma sweep, then the
    other seeds (so a partial run already covers every question once)."""
    main = [
        Cell(task, method, normalization, seed)
        for seed in seeds
        for task in tasks
        for normalization in normalizations
        for method in methods
    ]
    sweep = [
        Cell(task, SIGMA_VARIANT.name, "standard", seeds[0], sigma)
        for task in tasks
        for sigma in SIGMA_SWEEP
    ]
    return (
        [cell for cell in main if cell.seed == seeds[0]]
        + (sweep if sigma_sweep else [])
        + [cell for cell in main if cell.seed != seeds[0]]
    )


def noise_sweeps(cell: Cell) -> dict[str, tuple[float, ...]]:
    """Noise mode -> the levels ``cell`` is evaluated at."""
    if cell.sigma is not None:
        return {"mix": SIGMA_LEVELS}
    if NORMALIZATIONS[cell.normalization].policy == "paper":
        return {"mix": PAPER_LEVELS}
    return {"mix": EXTENDED_LEVELS, "gaussian": GAUSSIAN_FRACTIONS}


def run_cell(
    cell: Cell,
    quick: bool,
    data_dir: Path,
    sweeps: dict[str, tuple[float, ...]] | None = None,
) -> dict[str, Any]:
    """Train ``cell`` and evaluate its final weights at the levels of ``sweeps`` (noise mode ->
    levels; default :func:`noise_sweeps`); ``quick``: 20 epochs, the first two levels, 3
    episodes."""
    n_epochs, n_episodes = (20, 3) if quick else (1500, 30)
    demos, val, policy = prepare_cell(cell, quick, data_dir)
    log, train_s = train(
        policy, demos, n_epochs * VARIANTS[cell.method].epoch_factor, val_demos=val
    )
    evaluations = {}
    for mode, levels in (noise_sweeps(cell) if sweeps is None else sweeps).items():
        scale = {}
        if mode == "gaussian":  # fractions of each dim's demo std
            scale = {
                "obs_std": demos.observations.std(axis=0),
                "act_std": demos.actions.std(axis=0),
            }
        levels = levels[:2] if quick else levels
        rows = evaluate(policy, cell, levels, n_episodes, obs_mode=mode, act_mode=mode, **scale)
        evaluations[mode] = [asdict(row) for row in rows]
    return {
        "cell": asdict(cell),
        "train_seconds": train_s,
        "n_train_transitions": len(demos),
        "final_log": log[-1],
        "evaluations": evaluations,
    }


def _job(args: argparse.Namespace) -> tuple[list[Cell], RunCell]:
    cells = plan(
        tuple(args.tasks[:1]) if args.quick else tuple(args.tasks),
        (0,) if args.quick else tuple(range(args.seeds)),
        sigma_sweep=not args.quick and not args.no_sigma_sweep,
        methods=tuple(args.methods),
        normalizations=tuple(args.normalizations),
    )
    return cells, functools.partial(run_cell, quick=args.quick, data_dir=args.data_dir)


# ---------------------------------------------------------------------- report
NOTES = "metaworld_noise_notes.md"  # hand-written findings, included in the report
NORMS_SHOWN = ("paper", "paper-jittered", "standard")  # column / row order of the tables
REFERENCES = (("BC", "BC"), ("DeCIL", "DeCIL, paper settings"))
"""The methods (and their labels) that the sigma sweep is compared with."""


class Score(NamedTuple):
    """Sigma-sweep score: normalized return under noise, its SE from the episode SEMs, clean."""

    noisy: float
    se: float
    clean: float


def _methods(table: Table, task: str) -> list[str]:
    """The methods of METHODS that have results for ``task``, in METHODS order."""
    present = {key.method for key in table if key.task == task}
    return [method for method in METHODS if method in present]


def summary_lines(table: Table, tasks: list[str]) -> list[str]:
    """The tables that answer the study's questions: the fraction of the clean return kept at
    the paper's largest level, where each method breaks under a sane normalization, and the
    sigma sweep's score per sigma."""
    top = PAPER_LEVELS[-1]
    lines = [
        "## Summary",
        "",
        f"### Fraction of the clean return kept at the paper's largest level ({top:g}, mix)",
        "",
        *md_head(
            "task", "method", "paper (v2)", "paper norm.", "paper norm. + jitter", "standard norm."
        ),
    ]

    def kept(task: str, method: str, norm: str) -> str:
        series = Series(task, method, norm, None, "mix")
        clean, noisy = mean_at(table, series, 0.0), mean_at(table, series, top)
        return "–" if clean is None or noisy is None else f"{noisy / clean:.2f}"

    for task in tasks:
        for method in _methods(table, task):
            paper = PAPER_TABLE.get(task, {}).get(method)
            paper_kept = "–" if paper is None else f"{paper[-1] / paper[0]:.2f}"
            ratios = (kept(task, method, norm) for norm in NORMS_SHOWN)
            lines.append(md_row(task, method, paper_kept, *ratios))
    lines += [
        "",
        "### Where each method breaks (standard normalization, mix noise)",
        "",
        "First level whose mean return is below half of the clean return (`>` = never, up to "
        f"{EXTENDED_LEVELS[-1]:g}).",
        "",
        *md_head("task", "method", "clean return", "breaks at"),
    ]
    for task in tasks:
        for method in _methods(table, task):
            series = Series(task, method, "standard", None, "mix")
            clean = mean_at(table, series, 0.0)
            if clean is None:
                continue
            returns = [(level, mean_at(table, series, level)) for level in EXTENDED_LEVELS]
            broken = [level for level, r in returns if r is not None and r < clean / 2]
            breaks = f"{broken[0]:g}" if broken else f"> {EXTENDED_LEVELS[-1]:g}"
            lines.append(md_row(task, method, f"{clean:.0f}", breaks))
    sigma_scores = sigma_sweep_scores(table, tasks)
    if sigma_scores:
        lines += [
            "",
            "### DeCIL sigma sweep score",
            "",
            "Score: mean over tasks and the levels "
            + ", ".join(labels(SIGMA_LEVELS[1:]))
            + " of the return divided by the task's best clean return in the sweep (1.0 = no "
            "loss under noise). Only sigmas run on every task are ranked.",
            "",
            *md_head("sigma", "score under noise ± SE (episodes)", "clean score"),
        ]
        scored = [(f"{sigma:g}", score) for sigma, score in sorted(sigma_scores.items())]
        for method, label in REFERENCES:
            reference = sigma_sweep_scores(table, tasks, method).values()
            scored += [(f"{label} (all its seeds)", score) for score in reference]
        for label, s in scored:
            lines.append(md_row(label, f"{s.noisy:.3f} ± {s.se:.3f}", f"{s.clean:.3f}"))
    return lines + [""]


def sigma_sweep_scores(
    table: Table, tasks: list[str], method: str = SIGMA_VARIANT.name
) -> dict[float | None, Score]:
    """sigma -> Score of the sigma-sweep cells, for the sigmas run on every task that has sweep
    cells (see :func:`summary_lines`). With another ``method`` (e.g. ``"BC"``), its
    standard-normalization cells scored the same way, keyed ``None``."""
    sweep = SIGMA_VARIANT.name
    sweep_tasks = [t for t in tasks if any(k.task == t and k.method == sweep for k in table)]
    scores = {}
    for sigma in SIGMA_SWEEP if method == sweep else (None,):
        noisy, noisy_sem, clean = [], [], []
        for task in sweep_tasks:
            best = max(
                v.mean_return
                for k, v in table.items()
                if k.task == task and k.method == sweep and k.level == 0.0
            )
            series = Series(task, method, "standard", sigma, "mix")
            entries = [table.get(series.at(level)) for level in SIGMA_LEVELS]
            if any(e is None for e in entries):
                break
            clean.append(entries[0].mean_return / best)
            noisy += [e.mean_return / best for e in entries[1:]]
            noisy_sem += [e.sem_episodes / best for e in entries[1:]]
        else:
            if sweep_tasks:
                se = float(np.sqrt(np.sum(np.square(noisy_sem))) / len(noisy))
                scores[sigma] = Score(float(np.mean(noisy)), se, float(np.mean(clean)))
    return scores


def task_lines(table: Table, task: str) -> list[str]:
    """The report section of one task: one table per noise sweep."""
    methods = _methods(table, task)
    lines = [f"## {task}", "", "### mix noise at the paper's levels", ""]
    lines += md_head("method", "normalization", *labels(PAPER_LEVELS))
    for method in methods:
        for norm in NORMS_SHOWN:
            series = Series(task, method, norm, None, "mix")
            lines.append(series_row(f"{method} | {norm}", table, series, PAPER_LEVELS))
        if method in PAPER_TABLE.get(task, {}):
            paper = (f"{v:.0f}" for v in PAPER_TABLE[task][method])
            lines.append(md_row(f"{method} (paper, v2)", "paper", *paper))
    extended = [level for level in EXTENDED_LEVELS if level not in PAPER_LEVELS]
    gaussian = "gaussian noise, std = fraction × each dim's demo std (standard normalization)"
    for title, mode, levels in (
        ("mix noise beyond the paper's levels (standard normalization)", "mix", extended),
        (gaussian, "gaussian", GAUSSIAN_FRACTIONS),
    ):
        lines += ["", f"### {title}", "", *md_head("method", *labels(levels))]
        for method in methods:
            series = Series(task, method, "standard", None, mode)
            lines.append(series_row(method, table, series, levels))
    sweep = SIGMA_VARIANT.name
    sigmas = sorted({k.sigma for k in table if k.task == task and k.method == sweep})
    if sigmas:
        lines += ["", "### DeCIL sigma sweep (default settings, standard normalization, seed 0)"]
        lines += ["", *md_head("sigma", *labels(SIGMA_LEVELS))]
        rows = [(f"{label} (reference, all its seeds)", m, None) for m, label in REFERENCES]
        rows += [(f"{sigma:g}", sweep, sigma) for sigma in sigmas]
        for label, method, sigma in rows:
            series = Series(task, method, "standard", sigma, "mix")
            lines.append(series_row(label, table, series, SIGMA_LEVELS))
    return lines + [""]


def plot_task(table: Table, task: str, path: Path) -> None:
    """Return against the mix noise level, one curve per method and normalization."""
    curves = [
        series_curve(
            table, Series(task, method, norm, None, "mix"), f"{method} ({norm} norm.)", style
        )
        for method in _methods(table, task)
        for norm, style in (("standard", "-"), ("paper", "--"), ("paper-jittered", ":"))
    ]
    xlabel, ylabel = "mix noise level (0 plotted at 1e-5)", "return, mean ± std over seeds"
    plot_curves(path, [c for c in curves if c is not None], task, xlabel, ylabel)


def write_report(out: Path) -> Path:
    """Write metaworld_noise.md/.csv and a reward-vs-noise PNG per task from the cells in
    ``out/cells`` (``run_study`` calls it once there are some); into ``benchmarks/results/``
    for the default ``out``, else into ``out``. Returns metaworld_noise.md's path."""
    folder = report_dir(out, DEFAULT_OUT)
    cells = load_cells(out / "cells")
    table = aggregate(cells)
    tasks = sorted({k.task for k in table})
    lines = [
        "# MetaWorld under observation + action noise",
        "",
        "Generated by `python -m benchmarks.metaworld_noise report` from the finished cells in "
        "`cells/`. Each entry: mean return over seeds ± std over seeds (episode SEM when only one "
        "seed), then (final-step success rate; number of seeds). Final weights, no checkpoint "
        "selection. MetaWorld **v3** tasks with our scripted-expert demos, not the paper's v2 "
        "CCIL pickles.",
        "",
    ]
    lines += legacy_lines(cells)
    lines += notes_lines(folder / NOTES)
    lines += summary_lines(table, tasks)
    for task in tasks:
        lines += task_lines(table, task)
        plot_task(table, task, folder / f"metaworld_noise_{task}.png")
    train_times: dict[str, list[float]] = {}
    for cell in cells:
        train_times.setdefault(cell["cell"]["method"], []).append(cell["train_seconds"])
    lines += ["## Training time per run (1 CPU thread)", ""]
    for method, times in sorted(train_times.items()):
        lines.append(f"- {method}: {np.mean(times):.0f} s mean over {len(times)} runs")
    (folder / "metaworld_noise.md").write_text("\n".join(lines) + "\n")
    (folder / "metaworld_noise.csv").write_text("\n".join(csv_lines(table)) + "\n")
    return folder / "metaworld_noise.md"


def main() -> None:
    parser, run = study_parser(
        "metaworld_noise", __doc__, DEFAULT_OUT, "1 task, 1 seed, 3 demos, 20 epochs, 3 episodes"
    )
    run.add_argument("--data-dir", type=Path, default=DATA_DIR)
    run.add_argument("--tasks", nargs="+", default=list(TASKS), choices=MT50_TASKS)
    run.add_argument("--methods", nargs="+", default=["BC", "DeCIL"], choices=METHODS)
    run.add_argument(
        "--normalizations", nargs="+", default=list(NORMALIZATIONS), choices=NORMALIZATIONS
    )
    run.add_argument("--no-sigma-sweep", action="store_true")
    run_study(parser, _job, write_report)


if __name__ == "__main__":
    main()
