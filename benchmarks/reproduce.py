"""Regenerate every table and figure of the paper that the package reproduces, in one command.

The steps, each a study of this package run as its own process (resumable: finished cells
are stored and skipped, so an interrupted run picks up where it stopped):

1. the MetaWorld noise study (``benchmarks.metaworld_noise``; the paper's MetaWorld tables);
2. the Intersection tables (``benchmarks.intersection_tables``; spec 6.1, 6.2 and case 3);
3. Fig. 2, the sensitivity-reduction ratio (``benchmarks.sensitivity``);
4. Fig. 1, the vector field (``benchmarks.vector_field``);
5. the ablation, JointBC vs DeCIL (``benchmarks.ablation``).

    python -m benchmarks.reproduce [--workers 2] [--allow-dirty]   # make reproduce
    python -m benchmarks.reproduce --quick --out DIR      # make reproduce QUICK=1 (minutes)
    python -m benchmarks.reproduce --estimate             # the stored cells' time; runs nothing

The full run writes under ``benchmarks/results/``; ``--quick`` runs every study's smoke mode
into ``--out`` (default ``benchmarks/data/reproduce_quick``, not committed). Each step prints
its wall time and where its results were written.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    DATA_DIR,
    RESULTS,
    add_allow_dirty,
    cell_path,
    dirty_allowed,
    refuse_dirty_run,
)


@dataclass(frozen=True)
class Step:
    """One study: its module, whether it has a ``run`` subcommand taking ``--workers``, the
    result files it writes into the results folder, what its smoke run adds to ``--quick``
    (the smoke run checks that each step runs end to end, not every variant), and whether it
    stores cells (and so takes ``--allow-dirty``)."""

    title: str
    module: str
    pooled: bool
    outputs: tuple[str, ...]
    quick_args: tuple[str, ...] = ()
    stores_cells: bool = True

    def command(
        self, results: Path, quick: bool, workers: int, allow_dirty: bool = False
    ) -> list[str]:
        """The command line of this step writing into ``results``."""
        command = [sys.executable, "-m", f"benchmarks.{self.module}"]
        if self.pooled:
            # the study keeps its cells in <results>/<module>/cells and reports beside them
            command += ["run", "--workers", str(workers), "--out", str(results / self.module)]
        else:
            command += ["--out", str(results)]
        if allow_dirty and self.stores_cells:
            command.append("--allow-dirty")
        return command + (["--quick", *self.quick_args] if quick else [])

    def written(self, results: Path, name: str) -> Path:
        """Where output ``name`` is: in ``results``, or beside the cells of a study that keeps
        its report there when run outside ``benchmarks/results`` (the MetaWorld study)."""
        beside_cells = results / self.module / name
        return beside_cells if beside_cells.exists() else results / name


STEPS = (
    Step("MetaWorld noise study", "metaworld_noise", True, ("metaworld_noise.md", "metaworld_noise.csv"), ("--normalizations", "standard")),
    Step("Intersection tables", "intersection_tables", True, ("intersection_tables.md", "intersection_tables.csv", "intersection_tables.png"), ("--methods", "Expert", "BC", "DeCIL-joint", "MOReL", "DART")),
    Step("Fig. 2: sensitivity-reduction ratio", "sensitivity", False, ("sensitivity_ratio.md", "sensitivity_ratio.png")),
    Step("Fig. 1: vector field", "vector_field", False, ("vector_field.md", "vector_field.png"), stores_cells=False),
    Step("Ablation: JointBC vs DeCIL", "ablation", True, ("ablation.md", "ablation.csv")),
)  # fmt: skip
QUICK_OUT = DATA_DIR / "reproduce_quick"


def reproduce(
    results: Path,
    quick: bool,
    workers: int,
    steps: Sequence[Step] = STEPS,
    allow_dirty: bool = False,
) -> float:
    """Run ``steps`` one after another into ``results`` (``allow_dirty``: each study's
    ``--allow-dirty``); returns the total wall seconds.

    Raises:
        RuntimeError: a step failed (its output is above); later steps are not run, earlier
            results stay where they were written.
    """
    results.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for number, step in enumerate(steps, 1):
        print(f"[{number}/{len(steps)}] {step.title}", flush=True)
        step_start = time.perf_counter()
        done = subprocess.run(step.command(results, quick, workers, allow_dirty), check=False)
        if done.returncode != 0:
            raise RuntimeError(f"step {step.title!r} failed with exit code {done.returncode}")
        written = ", ".join(str(step.written(results, name)) for name in step.outputs)
        print(f"    {time.perf_counter() - step_start:.0f} s; wrote {written}", flush=True)
    total = time.perf_counter() - start
    print(f"reproduced {len(steps)} studies in {total:.0f} s into {results}", flush=True)
    return total


def reproduction_plans() -> dict[str, list[Any]]:
    """The cells that ``make reproduce`` runs, per pooled study (each study's default plan)."""
    from benchmarks import ablation, intersection_tables, metaworld_noise

    return {
        "metaworld_noise": metaworld_noise.plan(metaworld_noise.TASKS, (0, 1, 2), sigma_sweep=True),
        "intersection_tables": intersection_tables.plan(
            intersection_tables.DEMO_COUNTS, intersection_tables.METHODS
        ),
        "ablation": ablation.plan(ablation.TASKS, 3),
    }


ESTIMATED_FROM = {"ablation": "metaworld_noise"}
"""A study whose cells are another's ``run_cell`` at other levels: its missing cells are
estimated from that study's cells of the same method."""


def _measured_seconds(result: dict[str, Any]) -> float | None:
    """A stored cell's process seconds: its ``wall_seconds``, else (cells stored before the
    runner recorded them) its training seconds plus the time of its evaluations where their
    rows carry ``episodes_per_s``; None where the cell holds neither."""
    if result.get("wall_seconds"):
        return float(result["wall_seconds"])
    rows = [row for block in result.get("evaluations", {}).values() for row in block]
    if "train_seconds" in result and rows and all(row.get("episodes_per_s") for row in rows):
        evaluating = sum(row["n_episodes"] / row["episodes_per_s"] for row in rows)
        return float(result["train_seconds"]) + evaluating
    return None


def reproduction_rows() -> list[dict[str, str]]:
    """Process time of ``make reproduce``'s cells, as rows of ``speed.md`` (keys ``what``,
    ``ours``, ``floor``, ``ratio``, ``goal``) and of ``--estimate``.

    A stored cell counts its measured seconds (:func:`_measured_seconds`). Any other cell (not
    run yet, or stored without its time) is estimated by the mean of the measured cells of its
    method in its study (or in the study of :data:`ESTIMATED_FROM`); a cell with no such
    cell is left out and counted in its row. The wall time on 2 cores is the process time / 2
    (perfect packing of the cells on two workers: a lower bound)."""
    plans = reproduction_plans()
    measured_by_cell = {
        module: {
            cell: _measured_seconds(json.loads(path.read_text()))
            for cell in cells
            if (path := cell_path(RESULTS / module / "cells", cell)).exists()
        }
        for module, cells in plans.items()
    }
    by_method: dict[tuple[str, str], list[float]] = {}
    for module, measured in measured_by_cell.items():
        for cell, seconds in measured.items():
            if seconds is not None:
                by_method.setdefault((module, cell.method), []).append(seconds)

    rows, total = [], 0.0
    for module, cells in plans.items():
        known = [t for t in measured_by_cell[module].values() if t is not None]
        references = [
            by_method.get((module, cell.method))
            or by_method.get((ESTIMATED_FROM.get(module, module), cell.method))
            for cell in cells
            if measured_by_cell[module].get(cell) is None
        ]
        estimated = sum(float(np.mean(times)) for times in references if times)
        unknown = sum(1 for times in references if not times)
        total += sum(known) + estimated
        rows.append(
            {
                "what": f"`make reproduce`, {module}: {len(cells)} cells",
                "ours": f"{(sum(known) + estimated) / 3600:.1f} process-h",
                "floor": f"{len(known)} measured ({sum(known) / 3600:.1f} h), "
                f"{len(references) - unknown} estimated ({estimated / 3600:.1f} h)"
                + (f", {unknown} without a time to go by (not counted)" if unknown else ""),
                "ratio": "–",
                "goal": "–",
            }
        )
    wall = total / 2
    rows.append(
        {
            "what": "`make reproduce` on 2 cores (process time / 2: perfect packing, a lower "
            "bound; Fig. 1 and Fig. 2 add minutes)",
            "ours": f"{wall / 3600:.1f} h wall",
            "floor": f"{total / 3600:.1f} process-h",
            "ratio": "–",
            "goal": f"< 2 h ({'met' if wall < 7200 else 'not met'})",
        }
    )
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.reproduce", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="every study's smoke mode")
    parser.add_argument("--workers", type=int, default=2, help="processes per pooled study")
    parser.add_argument("--out", type=Path, default=None, help="results folder")
    add_allow_dirty(parser)
    parser.add_argument(
        "--estimate",
        action="store_true",
        help="print the process time of the stored cells and an estimate of the rest; run nothing",
    )
    args = parser.parse_args(argv)
    if args.estimate:
        for row in reproduction_rows():
            print(f"{row['what']}: {row['ours']} ({row['floor']})")
        return
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    results = args.out or (QUICK_OUT if args.quick else RESULTS)
    refuse_dirty_run(parser, dirty_allowed(args))  # before the first study, not at it
    try:
        reproduce(results, args.quick, args.workers, allow_dirty=args.allow_dirty)
    except RuntimeError as error:
        sys.exit(f"error: {error}")


if __name__ == "__main__":
    main()
