"""The paper's Intersection tables (spec 6.1, 6.2), with case 3 and every method of the package.

One cell is one method at one number of demos, holding ``N_RUNS`` runs. Run ``r`` trains on
its own fresh demos, the expert episodes seeded ``1000 * r`` onwards (the authors' ``run.sh``
collects new demos for each of its 10 runs), so the demos of a run are nested across demo
counts and shared by all methods (paired comparisons). Every trained policy is evaluated on
the same ``EVAL_EPISODES`` seeded episodes of each case:

- case 1: the training distribution;
- case 2: the human ignores the robot (``human="self_centered"``);
- case 3: the robot starts outside the training region (``start="shifted"``; the paper
  dropped it).

Settings: the authors' Intersection network size (hidden width 64, 2 layers; spec 1.10) for
every supervised method, every other setting the package default (6000 gradient steps);
StableBC model-free with ``controlled_dims=(0, 1)`` as the paper; DeCIL as the paper writes it
(``state_only``) and as the authors ran it (``joint``); MOReL with its package defaults (it
also sees the demos' rewards). DART gets the same number of expert labels as the others: the
first ``max(1, n // 5)`` demos, then up to 4 rounds of noise-injected expert episodes. BC,
NoisyBC, JointBC and DeCIL train their 10 runs as one batched model
(``sb3_decil.trainer.learn_many``, equal to training each alone up to float rounding); DART's
10 runs go in lockstep, each round's 10 learners batched
(``sb3_decil.algorithms.dart.learn_many_from_expert``, likewise); the other methods train one
run after another. The ``Expert`` cell evaluates the demonstrator per case as the package runs
it (the gym env, ``EXPERT_EPISODES`` episodes) and as the original code computes it
(``benchmarks.reference.intersection``, one candidate at a time, on half as many episodes).

    python -m benchmarks.intersection_tables run [--demos 10 2 ...] [--methods ...] [--workers 2]
    python -m benchmarks.intersection_tables run --quick --out /tmp/tables   # smoke (~1 min)
    python -m benchmarks.intersection_tables report

Results: ``benchmarks/results/intersection_tables.md`` (+ ``.csv``, ``.png``); cells under
``benchmarks/results/intersection_tables/cells/``.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.common import (
    RESULTS,
    Cell,
    RunCell,
    Variant,
    legacy_lines,
    load_cells,
    run_study,
    study_parser,
)
from benchmarks.reference.intersection import reference_rollout_demonstrators
from benchmarks.report import md_head, md_row, notes_lines, pyplot
from sb3_decil import (
    BC,
    DART,
    DeCIL,
    Demos,
    DiffusionPolicy,
    IntersectionExpert,
    JointBC,
    MOReL,
    NoisyBC,
    StableBC,
)
from sb3_decil.algorithms.dart import learn_many_from_demos, learn_many_from_expert
from sb3_decil.envs import INTERSECTION_CASES, INTERSECTION_ID
from sb3_decil.envs.intersection import intersection_step_cost
from sb3_decil.evaluation import evaluate
from sb3_decil.trainer import learn_many

DEFAULT_OUT = RESULTS / "intersection_tables"
NOTES = "intersection_tables_notes.md"
"""Findings in words, written by hand beside the report and included at its top."""
BATCHED_CLASSES = (BC, NoisyBC, JointBC, DeCIL)
"""The classes whose 10 runs this study trains as one model (the others one after another)."""
DEMO_COUNTS = (10, 2, 5, 20, 50)
"""Numbers of demos of the paper's tables, in run order (10 first: the closing-note column)."""
N_RUNS = 10
EVAL_EPISODES, EVAL_SEED = 200, 10_000
EXPERT_EPISODES = 2000
CASES: dict[str, dict[str, str]] = {**INTERSECTION_CASES, "case 3": {"start": "shifted"}}
"""The paper's three Intersection cases: the registered two, and the shifted start."""
NETWORK = {"hidden_dim": 64, "n_layers": 2}
"""The authors' Intersection MLP size (spec 1.10)."""
EXPERT = "Expert"
VARIANTS = {
    variant.name: variant
    for variant in (
        Variant("BC", BC, NETWORK),
        Variant("NoisyBC", NoisyBC, NETWORK),
        Variant("JointBC", JointBC, NETWORK),
        Variant("StableBC", StableBC, {**NETWORK, "controlled_dims": (0, 1)}),
        Variant("DeCIL", DeCIL, NETWORK),
        Variant("DeCIL-joint", DeCIL, {**NETWORK, "variant": "joint"}),
        Variant("DiffusionPolicy", DiffusionPolicy, NETWORK),
        Variant("MOReL", MOReL),
        Variant("DART", DART, NETWORK),
    )
}
METHODS = (EXPERT, *VARIANTS)
PAPER: dict[str, dict[str, dict[int, str]]] = {
    "case 1": {
        "BC": {2: "6.95 ± 0.52", 5: "11.10 ± 1.11", 10: "11.89 ± 1.55", 20: "13.08 ± 0.66", 50: "14.05 ± 0.30"},
        "NoisyBC": {2: "6.99 ± 0.64", 5: "11.58 ± 1.20", 10: "12.21 ± 1.20", 20: "13.11 ± 0.68", 50: "14.00 ± 0.08"},
        "StableBC": {2: "10.66 ± 1.09", 5: "12.19 ± 2.75", 10: "13.51 ± 0.42", 20: "14.10 ± 0.55", 50: "14.88 ± 0.33"},
        "DeCIL": {2: "8.99 ± 0.37", 5: "10.76 ± 2.07", 10: "12.22 ± 0.78", 20: "13.30 ± 0.95", 50: "14.53 ± 0.14"},
        "MOReL": {2: "9.02 ± 3.64", 5: "11.44 ± 2.68", 10: "11.64 ± 2.49", 20: "14.06 ± 2.61", 50: "12.20 ± 3.64"},
    },
    "case 2": {
        "BC": {2: "7.73 ± 1.56", 5: "12.08 ± 0.98", 10: "14.19 ± 2.40", 20: "15.49 ± 0.37", 50: "16.60 ± 0.21"},
        "NoisyBC": {2: "7.47 ± 2.16", 5: "13.79 ± 1.18", 10: "14.36 ± 1.70", 20: "15.45 ± 0.37", 50: "16.19 ± 0.39"},
        "StableBC": {2: "12.34 ± 1.43", 5: "15.05 ± 2.95", 10: "15.96 ± 0.58", 20: "16.68 ± 0.70", 50: "17.27 ± 0.43"},
        "DeCIL": {2: "9.80 ± 0.27", 5: "13.40 ± 0.67", 10: "14.71 ± 0.98", 20: "15.39 ± 0.81", 50: "16.53 ± 0.34"},
    },
}  # fmt: skip
"""The paper's tables (spec 6.1, 6.2): mean ± (most plausibly) std over its 10 runs. The
paper's DeCIL is what the authors ran, our ``DeCIL-joint``; case 3 is not in the paper."""


def _task(n_demos: int) -> str:
    return f"{n_demos}demos"


def _n_demos(task: str) -> int:
    return int(task.removesuffix("demos"))


def run_demos(run: int, n_demos: int) -> Demos:
    """The demos of run ``run``: expert episodes seeded ``1000 * run`` onwards."""
    return Demos.collect(gym.make(INTERSECTION_ID), IntersectionExpert(), n_demos, seed=1000 * run)


def dart_schedule(n_demos: int) -> tuple[int, int, int]:
    """(initial demos, rounds, episodes per round) giving DART ``n_demos`` episodes of labels."""
    initial = max(1, n_demos // 5)
    rounds = min(4, n_demos - initial)
    return initial, rounds, (n_demos - initial) // rounds


def _train(
    variant: Variant, cell: Cell, demos: Sequence[Demos], quick: bool
) -> tuple[list[Any], list[float], bool]:
    """Trained policies of the runs, each run's training seconds, and whether they were batched."""
    env = gym.make(INTERSECTION_ID)
    quick_rl = {"rl_steps": 2048} if quick and variant.policy is MOReL else {}
    policies = [
        variant.build(cell, env.observation_space, env.action_space, seed=run, **quick_rl)
        for run in range(len(demos))
    ]
    n_epochs = 3 if quick else None  # None: each method's default budget
    k, start = len(policies), time.perf_counter()
    if type(policies[0]) in BATCHED_CLASSES:
        learn_many(policies, list(demos), n_epochs=n_epochs)
        return policies, [(time.perf_counter() - start) / k] * k, True
    if variant.policy is DART:  # the runs in lockstep, each round's learners batched
        initial, rounds, per_round = dart_schedule(_n_demos(cell.task))
        first = [data.select_episodes(range(initial)) for data in demos]
        learn_many_from_demos(policies, first, n_epochs=n_epochs)
        learn_many_from_expert(
            policies,
            lambda seed: gym.make(INTERSECTION_ID),
            [IntersectionExpert() for _ in policies],
            n_iterations=rounds,
            episodes_per_iteration=per_round,
            seeds=[1000 * run + 500 for run in range(k)],
            n_epochs=n_epochs,
        )
        return policies, [(time.perf_counter() - start) / k] * k, True
    seconds = []
    for policy, data in zip(policies, demos, strict=True):
        start = time.perf_counter()
        policy.learn_from_demos(data, n_epochs=n_epochs)
        seconds.append(time.perf_counter() - start)
    return policies, seconds, False


def reference_expert_returns(case: str, n_episodes: int, seed: int) -> np.ndarray:
    """Expert returns of ``case`` computed as the original code does (one candidate at a time,
    ``benchmarks.reference.intersection``), with start states drawn as its ``rollout.py``."""
    rng = np.random.default_rng(seed)
    x0 = np.stack([rng.uniform(-10, 0, n_episodes), rng.uniform(-10, 10, n_episodes)], axis=1)
    if CASES[case].get("start") == "shifted":
        upper = rng.random(n_episodes) < 0.5
        x0[:, 1] = np.where(
            upper, rng.uniform(10, 15, n_episodes), rng.uniform(-15, -10, n_episodes)
        )
    y0 = np.stack([rng.uniform(-10, 10, n_episodes), rng.uniform(-10, 0, n_episodes)], axis=1)
    human = CASES[case].get("human", "boltzmann")
    states, robot, _ = reference_rollout_demonstrators(x0, y0, rng, human=human)
    costs = intersection_step_cost(states[:, :-1, :2], robot, states[:, :-1, 2:])
    return -costs.sum(axis=1)


def _summary(returns: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(returns.mean()),
        "sem": float(returns.std(ddof=1) / np.sqrt(len(returns))),
        "n": len(returns),
    }


def run_cell(cell: Cell, quick: bool = False) -> dict[str, Any]:
    """Train and evaluate the ``N_RUNS`` runs of ``cell`` (module docstring)."""
    n_runs = 2 if quick else N_RUNS
    episodes = 10 if quick else EVAL_EPISODES
    if cell.method == EXPERT:
        n_expert = 20 if quick else EXPERT_EPISODES
        cases = {}
        for case, env_kwargs in CASES.items():
            ours = evaluate(
                IntersectionExpert(), INTERSECTION_ID, n_expert, seed=EVAL_SEED, n_envs=50,
                env_kwargs=env_kwargs,
            )  # fmt: skip
            reference = reference_expert_returns(case, max(n_expert // 2, 10), seed=EVAL_SEED)
            cases[case] = {"package": _summary(ours.returns), "original": _summary(reference)}
        return {"cell": cell.__dict__, "expert": cases}
    demos = [run_demos(run, _n_demos(cell.task)) for run in range(n_runs)]
    policies, seconds, batched = _train(VARIANTS[cell.method], cell, demos, quick)
    runs = []
    for run, (policy, train_seconds) in enumerate(zip(policies, seconds, strict=True)):
        results = {
            case: _summary(
                evaluate(
                    policy, INTERSECTION_ID, episodes, seed=EVAL_SEED, n_envs=50,
                    env_kwargs=env_kwargs,
                ).returns
            )
            for case, env_kwargs in CASES.items()
        }  # fmt: skip
        runs.append({"run": run, "train_seconds": train_seconds, "cases": results})
    return {"cell": cell.__dict__, "batched": batched, "runs": runs}


def plan(demo_counts: Sequence[int], methods: Sequence[str]) -> list[Cell]:
    """The expert cell, then every (demo count, method) cell, demo-count-major."""
    cells = [Cell("expert", EXPERT, "standard", 0)] if EXPERT in methods else []
    return cells + [
        Cell(_task(n), method, "standard", 0)
        for n in demo_counts
        for method in methods
        if method != EXPERT
    ]


# ---------------------------------------------------------------------- report
def _run_means(cell: dict[str, Any], case: str) -> np.ndarray:
    return np.array([run["cases"][case]["mean"] for run in cell["runs"]])


def _fmt_runs(means: np.ndarray) -> str:
    """mean ± std over runs (ddof 1; the paper's most plausible ±) [SEM over runs]."""
    if len(means) < 2:
        return f"{means.mean():.2f}"
    std = means.std(ddof=1)
    return f"{means.mean():.2f} ± {std:.2f} [{std / np.sqrt(len(means)):.2f}]"


def write_report(out: Path) -> Path:
    """The markdown tables (one per case), the CSV and the PNG from the stored cells."""
    cells = load_cells(out / "cells")
    by_key = {(c["cell"]["task"], c["cell"]["method"]): c for c in cells}
    expert = by_key.get(("expert", EXPERT))
    counts = sorted({_n_demos(t) for t, m in by_key if m != EXPERT})
    methods = [m for m in VARIANTS if any(m == k[1] for k in by_key)]
    lines = [
        "# The paper's Intersection tables, regenerated",
        "",
        "Generated by `python -m benchmarks.intersection_tables report` from the cells under",
        "`benchmarks/results/intersection_tables/cells/` (made by `... run`; each records its",
        "command, commit and versions). Return = −cost (higher is better). Each entry: mean ± std",
        f"over the runs of each run's mean over {EVAL_EPISODES} seeded episodes [SEM over runs];",
        "every run has its own fresh demos. The row (paper X) under a method is the paper's entry",
        "(its 10 runs); the paper's DeCIL is what the authors ran, our DeCIL-joint.",
        "",
    ]
    lines += legacy_lines(cells)
    lines += notes_lines(out.parent / NOTES)
    if expert is not None:
        lines += [
            "Expert (the demonstrator as the robot; mean ± SEM over episodes): package env vs "
            "the original code's per-candidate loop (`benchmarks/reference/intersection.py`):",
            "",
            *md_head("case", "package", "original code", "episodes (package / original)"),
        ]
        for case, result in expert["expert"].items():
            ours, original = result["package"], result["original"]
            lines.append(
                md_row(
                    case,
                    f"{ours['mean']:.2f} ± {ours['sem']:.2f}",
                    f"{original['mean']:.2f} ± {original['sem']:.2f}",
                    f"{ours['n']} / {original['n']}",
                )
            )
        lines.append("")
    for case in CASES:
        lines += [f"## {case}", "", *md_head("method", *(f"{n} demos" for n in counts))]
        for method in methods:
            values = []
            for n in counts:
                cell = by_key.get((_task(n), method))
                values.append("–" if cell is None else _fmt_runs(_run_means(cell, case)))
            lines.append(md_row(method, *values))
            paper_name = "DeCIL" if method == "DeCIL-joint" else method
            paper = PAPER.get(case, {}).get(paper_name)
            if paper is not None and method != "DeCIL":
                lines.append(md_row(f"(paper {paper_name})", *(paper.get(n, "–") for n in counts)))
        lines.append("")
    lines += [
        "## Paired against BC",
        "",
        "Method − BC on the same demos and evaluation episodes, run by run: mean ± SEM over the",
        "runs (case 1 / case 2 / case 3).",
        "",
        *md_head("method", *(f"{n} demos" for n in counts)),
    ]
    for method in (m for m in methods if m != "BC"):
        values = []
        for n in counts:
            cell, bc = by_key.get((_task(n), method)), by_key.get((_task(n), "BC"))
            if cell is None or bc is None:
                values.append("–")
                continue
            differences = [_run_means(cell, case) - _run_means(bc, case) for case in CASES]
            values.append(
                " / ".join(
                    f"{d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f}" for d in differences
                )
            )
        lines.append(md_row(method, *values))
    lines.append("")
    missing = [
        f"{method} at {n} demos"
        for n in DEMO_COUNTS
        for method in VARIANTS
        if (_task(n), method) not in by_key
    ]
    lines += [
        "## Cells not run yet",
        "",
        ("none" if not missing else ", ".join(missing) + " (not run yet: the study is resumable)"),
        "",
        "## Training time",
        "",
        *md_head("method", *(f"{n} demos" for n in counts), "how"),
    ]
    for method in methods:
        times = []
        how = ""
        for n in counts:
            cell = by_key.get((_task(n), method))
            if cell is None:
                times.append("–")
                continue
            times.append(f"{sum(run['train_seconds'] for run in cell['runs']):.0f} s")
            runs = len(cell["runs"])
            how = (
                "one run after another"
                if not cell["batched"]
                else f"{runs} runs in lockstep, each round's learners batched"
                if method.startswith("DART")
                else f"{runs} runs as one batched model"
            )
        lines.append(md_row(method, *times, how))
    lines += [
        "",
        "Seconds of one CPU thread for all runs of a cell, on a shared 2-core machine.",
        "",
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    (out.parent / "intersection_tables.md").write_text("\n".join(lines))
    _write_csv(cells, out.parent / "intersection_tables.csv")
    _plot(by_key, counts, methods, out.parent / "intersection_tables.png")
    return out.parent / "intersection_tables.md"


def _write_csv(cells: list[dict[str, Any]], path: Path) -> None:
    """One line per (demo count, method, run, case): the run's mean return and episode SEM."""
    columns = ("n_demos", "method", "run", "case", "mean_return", "sem_episodes", "n_episodes")
    lines = [",".join(columns + ("train_seconds",))]
    for cell in cells:
        for run in cell.get("runs", []):
            for case, result in run["cases"].items():
                lines.append(
                    f"{_n_demos(cell['cell']['task'])},{cell['cell']['method']},{run['run']},"
                    f"{case},{result['mean']:.6g},{result['sem']:.6g},{result['n']},"
                    f"{run['train_seconds']:.3g}"
                )
    path.write_text("\n".join(lines) + "\n")


def _plot(
    by_key: dict[tuple[str, str], dict[str, Any]], counts: list[int], methods: list[str], path: Path
) -> None:
    plt = pyplot()
    if plt is None:
        return
    figure, axes = plt.subplots(1, len(CASES), figsize=(4.2 * len(CASES), 3.4), squeeze=False)
    for axis, case in zip(axes[0], CASES, strict=True):
        for method in methods:
            points = [
                (n, _run_means(by_key[(_task(n), method)], case))
                for n in counts
                if (_task(n), method) in by_key
            ]
            if points:
                axis.errorbar(
                    [n for n, _ in points], [m.mean() for _, m in points],
                    yerr=[m.std(ddof=1) / np.sqrt(len(m)) if len(m) > 1 else 0 for _, m in points],
                    marker="o", capsize=2, label=method,
                )  # fmt: skip
        expert = by_key.get(("expert", EXPERT))
        if expert is not None:
            axis.axhline(expert["expert"][case]["package"]["mean"], color="k", ls="--", lw=1)
        axis.set_xscale("log")
        axis.set_xticks(counts, [str(n) for n in counts])
        axis.set_title(case, fontsize=9)
        axis.set_xlabel("number of demos")
    axes[0][0].set_ylabel("return (−cost); dashed: expert")
    axes[0][-1].legend(fontsize=6)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _job(args: argparse.Namespace) -> tuple[list[Cell], RunCell]:
    demo_counts = args.demos[:1] if args.quick else args.demos
    return plan(demo_counts, args.methods), functools.partial(run_cell, quick=args.quick)


def main(argv: Sequence[str] | None = None) -> None:
    parser, run = study_parser(
        "intersection_tables", __doc__, DEFAULT_OUT, "2 runs, 3 epochs, 10 episodes", seeds=False
    )
    run.add_argument("--demos", nargs="+", type=int, default=list(DEMO_COUNTS), choices=DEMO_COUNTS)
    run.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    run_study(parser, _job, write_report, argv)


if __name__ == "__main__":
    main()
