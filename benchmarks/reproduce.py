"""Regenerate every table and figure of the paper that the package reproduces, in one command.

The steps, each a study of this package run as its own process (resumable: finished cells
are stored and skipped, so an interrupted run picks up where it stopped):

1. the MetaWorld noise study (``benchmarks.metaworld_noise``; the paper's MetaWorld tables);
2. the Intersection tables (``benchmarks.intersection_tables``; spec 6.1, 6.2 and case 3);
3. Fig. 2, the sensitivity-reduction ratio (``benchmarks.sensitivity``);
4. Fig. 1, the vector field (``benchmarks.vector_field``);
5. the ablation, JointBC vs DeCIL (``benchmarks.ablation``).

    python -m benchmarks.reproduce [--workers 2]          # make reproduce
    python -m benchmarks.reproduce --quick --out DIR      # make reproduce QUICK=1 (minutes)

The full run writes under ``benchmarks/results/``; ``--quick`` runs every study's smoke mode
into ``--out`` (default ``benchmarks/data/reproduce_quick``, not committed). Each step prints
its wall time and where its results were written.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from benchmarks.common import DATA_DIR, RESULTS


@dataclass(frozen=True)
class Step:
    """One study: its module, whether it has a ``run`` subcommand taking ``--workers``, the
    result files it writes into the results folder, and what its smoke run adds to ``--quick``
    (the smoke run checks that each step runs end to end, not every variant)."""

    title: str
    module: str
    pooled: bool
    outputs: tuple[str, ...]
    quick_args: tuple[str, ...] = ()

    def command(self, results: Path, quick: bool, workers: int) -> list[str]:
        """The command line of this step writing into ``results``."""
        command = [sys.executable, "-m", f"benchmarks.{self.module}"]
        if self.pooled:
            # the study keeps its cells in <results>/<module>/cells and reports beside them
            command += ["run", "--workers", str(workers), "--out", str(results / self.module)]
        else:
            command += ["--out", str(results)]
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
    Step("Fig. 1: vector field", "vector_field", False, ("vector_field.md", "vector_field.png")),
    Step("Ablation: JointBC vs DeCIL", "ablation", True, ("ablation.md", "ablation.csv")),
)  # fmt: skip
QUICK_OUT = DATA_DIR / "reproduce_quick"


def reproduce(results: Path, quick: bool, workers: int, steps: Sequence[Step] = STEPS) -> float:
    """Run ``steps`` one after another into ``results``; returns the total wall seconds.

    Raises:
        RuntimeError: a step failed (its output is above); later steps are not run, earlier
            results stay where they were written.
    """
    results.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for number, step in enumerate(steps, 1):
        print(f"[{number}/{len(steps)}] {step.title}", flush=True)
        step_start = time.perf_counter()
        done = subprocess.run(step.command(results, quick, workers), check=False)
        if done.returncode != 0:
            raise RuntimeError(f"step {step.title!r} failed with exit code {done.returncode}")
        written = ", ".join(str(step.written(results, name)) for name in step.outputs)
        print(f"    {time.perf_counter() - step_start:.0f} s; wrote {written}", flush=True)
    total = time.perf_counter() - start
    print(f"reproduced {len(steps)} studies in {total:.0f} s into {results}", flush=True)
    return total


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.reproduce", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="every study's smoke mode")
    parser.add_argument("--workers", type=int, default=2, help="processes per pooled study")
    parser.add_argument("--out", type=Path, default=None, help="results folder")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    results = args.out or (QUICK_OUT if args.quick else RESULTS)
    try:
        reproduce(results, args.quick, args.workers)
    except RuntimeError as error:
        sys.exit(f"error: {error}")


if __name__ == "__main__":
    main()
