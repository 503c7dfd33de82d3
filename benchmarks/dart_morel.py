"""DART and MOReL beside BC and DeCIL on Intersection, 10 demos (DART: the same 200 labels).

Per seed s, the 10 demos are the expert episodes seeded 100*s .. 100*s + 9. BC, DeCIL and
MOReL train on them; DART starts from the first 2 of them (iteration 0, Sigma_0 = 0) and then
queries the expert for 4 rounds of 2 noise-injected episodes, so it also sees 10 episodes =
200 expert labels. Every policy is evaluated on 200 episodes of case 1 and of case 2 (the
human ignores the robot), seeded from 10000 (``sb3_decil.evaluation.evaluate``).

    python -m benchmarks.dart_morel run [--methods BC DART ...] [--seeds 0 1 2]
    python -m benchmarks.dart_morel run --quick     # tiny budgets, 1 seed, 10 episodes
    python -m benchmarks.dart_morel run --metaworld [TASK ...]  # DART, MOReL on MetaWorld
    python -m benchmarks.dart_morel report

``--metaworld`` runs DART and MOReL (``--methods`` picks among :data:`METAWORLD_METHODS`) on
the MetaWorld study tasks (default: all three) with the protocol of ``benchmarks.metaworld_noise``
(seed 0, standard normalization, 30 episodes per mix-noise level from evaluation seed 100000).
DART (the paper's optimizer): its first 2 training demos, then 3 rounds of 2 noise-injected
expert episodes (8 episodes of labels, as BC's 8 training demos). MOReL: the 8 training demos
and their rewards, package defaults; MOReL-fit6000: the same with ``fit_steps=6000``, the
gradient steps of BC's cell, for the models and the BC initialization. BC is that study's
stored cell.

Resumable: one JSON per cell under ``results/dart_morel/`` (``--quick``: under
``benchmarks/data/dart_morel_quick/``, not committed); the report is
``results/dart_morel.md``.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.common import (
    DATA_DIR,
    RESULTS,
    Cell,
    add_allow_dirty,
    check_run_target,
    dirty_allowed,
    legacy_lines,
    load_cells,
    run_cells,
)
from benchmarks.report import md_head, md_row
from sb3_decil import BC, DART, DeCIL, Demos, IntersectionExpert, MOReL
from sb3_decil.envs import INTERSECTION_CASES, INTERSECTION_ID
from sb3_decil.evaluation import evaluate

OUT = RESULTS / "dart_morel"
QUICK_OUT = DATA_DIR / "dart_morel_quick"
TASK = "intersection"
N_DEMOS, DART_INITIAL, DART_ROUNDS, DART_EPISODES = 10, 2, 4, 2
EVAL_EPISODES, EVAL_SEED = 200, 10_000
CASES = INTERSECTION_CASES
METHODS = (
    "expert",
    "BC",
    "DeCIL",
    "DART",
    "DART-alpha2",
    "DART-DeCIL",
    "MOReL",
    "MOReL-known-reward",
)
PAPER = {  # decil_paper.tex, Intersection tables, 10 demos (mean +- std over runs)
    "case 1": {"BC": "11.89 ± 1.55", "DeCIL": "12.22 ± 0.78", "MOReL": "11.64 ± 2.49"},
    "case 2": {"BC": "14.19 ± 2.40", "DeCIL": "14.71 ± 0.98", "MOReL": "not reported"},
}
PAPER_MOREL_CASE1 = {2: 9.02, 5: 11.44, 10: 11.64, 20: 14.06, 50: 12.20}
METAWORLD_TASKS = ("drawer-close-v3", "button-press-topdown-v3", "coffee-pull-v3")
METAWORLD_LEVELS = (0.0, 1e-3, 1e-2, 3e-2, 0.1)
METAWORLD_EPISODES, METAWORLD_ROUNDS = 30, 3
METAWORLD_METHODS = ("DART", "MOReL", "MOReL-fit6000")
METAWORLD_CELLS = RESULTS / "metaworld_noise" / "cells"
"""Where BC's stored cells of each task are (``<task>__BC__standard__s0.json``)."""


def build(method: str, env: gym.Env, seed: int, quick: bool) -> Any:
    """The untrained policy of ``method`` (package defaults; MOReL-fit6000: ``fit_steps=6000``;
    quick: one PPO update)."""
    spaces = (env.observation_space, env.action_space)
    rl = {"rl_steps": 2048} if quick else {}
    return {
        "BC": lambda: BC(*spaces, seed=seed),
        "DeCIL": lambda: DeCIL(*spaces, seed=seed),
        "DART": lambda: DART(*spaces, seed=seed),
        "DART-alpha2": lambda: DART(*spaces, seed=seed, alpha=2.0),  # tr Sigma = 2 / 20
        "DART-DeCIL": lambda: DART(*spaces, seed=seed, learner="DeCIL"),
        "MOReL": lambda: MOReL(*spaces, seed=seed, **rl),
        "MOReL-fit6000": lambda: MOReL(*spaces, seed=seed, fit_steps=6000, **rl),
        "MOReL-known-reward": lambda: MOReL(*spaces, seed=seed, reward="intersection", **rl),
    }[method]()


def train_dart(
    policy: DART,
    initial: Demos,
    make_env: Any,
    expert: Any,
    rounds: tuple[int, int],
    seed: int,
    n_epochs: int | None,
) -> list[dict[str, Any]]:
    """DART's iteration 0 on the ``initial`` demos, then ``rounds`` = (iterations, episodes per
    iteration) of noise-injected expert rollouts; returns its per-iteration history."""
    policy.learn_from_demos(initial, n_epochs=n_epochs)
    n_iterations, per_round = rounds
    return policy.learn_from_expert(
        make_env,
        expert,
        n_iterations=n_iterations,
        episodes_per_iteration=per_round,
        seed=seed,
        n_epochs=n_epochs,
    )


def run_cell(cell: Cell, quick: bool) -> dict[str, Any]:
    """Train ``cell.method`` on seed ``cell.seed``'s demos (module docstring) and evaluate it."""
    env = gym.make(INTERSECTION_ID)
    n_epochs = 3 if quick else None  # None: each method's default budget
    rounds, per_round = (1, 1) if quick else (DART_ROUNDS, DART_EPISODES)
    episodes = 10 if quick else EVAL_EPISODES
    demos = Demos.collect(env, IntersectionExpert(), N_DEMOS, seed=100 * cell.seed)
    info: dict[str, Any] = {}
    start = time.perf_counter()
    if cell.method == "expert":
        policy, labels = IntersectionExpert(), 0
    else:
        policy = build(cell.method, env, cell.seed, quick)
        if isinstance(policy, DART):
            info["dart_history"] = train_dart(
                policy,
                demos.select_episodes(range(DART_INITIAL)),
                lambda seed: gym.make(INTERSECTION_ID),
                IntersectionExpert(),
                (rounds, per_round),
                cell.seed,
                n_epochs,
            )
            labels = len(policy.data)
        else:
            policy.learn_from_demos(demos, n_epochs=n_epochs)
            labels = len(demos)
        if isinstance(policy, MOReL):
            info["morel"] = policy.training_info
    train_seconds = time.perf_counter() - start
    results = {}
    for case, env_kwargs in CASES.items():
        result = evaluate(policy, INTERSECTION_ID, episodes, seed=EVAL_SEED, env_kwargs=env_kwargs)
        results[case] = {"mean": result.mean, "sem": result.sem, "n": len(result.returns)}
    return {
        "cell": asdict(cell),
        "train_seconds": train_seconds,
        "labels": labels,
        "results": results,
        **info,
    }


def run_metaworld_cell(cell: Cell, quick: bool, data_dir: Path) -> dict[str, Any]:
    """DART or MOReL on ``cell.task`` against BC's demos of ``benchmarks.metaworld_noise``
    (module docstring); ``quick``: 3 demos, 1 round of 1 episode, 20 epochs, one PPO update,
    2 levels, 2 episodes."""
    from benchmarks.metaworld_setup import OPTIMIZER, cell_demos
    from benchmarks.metaworld_setup import evaluate as evaluate_metaworld
    from sb3_decil.envs.metaworld import make_metaworld_env, metaworld_expert

    train, _ = cell_demos(Cell(cell.task, "BC", cell.normalization, cell.seed), quick, data_dir)
    env = make_metaworld_env(cell.task, seed=cell.seed)
    spaces = (env.observation_space, env.action_space)
    if cell.method == "DART":
        policy: Any = DART(*spaces, seed=cell.seed, **OPTIMIZER)  # 6000 steps per retraining
    else:
        policy = build(cell.method, env, cell.seed, quick)
    env.close()
    n_epochs = 20 if quick else None  # None: each method's default budget
    info: dict[str, Any] = {}
    start = time.perf_counter()
    if cell.method == "DART":
        rounds, per_round = (1, 1) if quick else (METAWORLD_ROUNDS, 2)
        info["dart_history"] = train_dart(
            policy,
            train.select_episodes(range(2)),
            functools.partial(make_metaworld_env, cell.task),
            metaworld_expert(cell.task),
            (rounds, per_round),
            cell.seed,
            n_epochs,
        )
        labels = len(policy.data)
    else:
        policy.learn_from_demos(train, n_epochs=n_epochs)
        info["morel"] = policy.training_info
        labels = len(train)
    train_seconds = time.perf_counter() - start
    levels = METAWORLD_LEVELS[:2] if quick else METAWORLD_LEVELS
    episodes = 2 if quick else METAWORLD_EPISODES
    rows = evaluate_metaworld(policy, cell, levels, episodes, obs_mode="mix", act_mode="mix")
    return {
        "cell": asdict(cell),
        "train_seconds": train_seconds,
        "labels": labels,
        **info,
        "mix": [asdict(row) for row in rows],
    }


def _metaworld_lines(task: str, cells: list[dict[str, Any]]) -> list[str]:
    """The MetaWorld section of ``task`` in the report: DART's and MOReL's cells beside BC's
    stored one."""
    bc_path = METAWORLD_CELLS / f"{task}__BC__standard__s0.json"
    bc = json.loads(bc_path.read_text()) if bc_path.exists() else None
    lines = [
        f"## DART and MOReL on MetaWorld {task} (seed 0)",
        "",
        "Mean return (success rate at the final step) over 30 episodes per mix-noise level on "
        "observations and actions, evaluation seed 100000, standard normalization. BC: the "
        "stored `metaworld_noise` cell (8 demos = 4000 labels, 1500 epochs = 6000 gradient "
        "steps, the paper's optimizer). DART (the paper's optimizer): 2 of those demos, then 3 "
        "rounds of 2 noise-injected expert episodes (4000 labels), each round retrained for "
        "6000 gradient steps. MOReL: the 8 demos with their rewards, package defaults (300 "
        "model and BC-initialization steps, 20480 PPO steps); MOReL-fit6000: 6000 of those "
        "steps.",
        "",
        *md_head("method", *(f"{level:g}" for level in METAWORLD_LEVELS), "train time (s)"),
    ]

    def row(name: str, rows: list[dict[str, Any]], seconds: float) -> str:
        by_level = {r["level"]: r for r in rows}
        values = [
            f"{by_level[level]['mean_return']:.0f} ({by_level[level]['success_final']:.2f})"
            if level in by_level
            else "-"
            for level in METAWORLD_LEVELS
        ]
        return md_row(name, *values, f"{seconds:.0f}")

    if bc is not None:
        lines.append(row("BC", bc["evaluations"]["mix"], bc["train_seconds"]))
    notes = []
    for cell in sorted(cells, key=lambda c: METAWORLD_METHODS.index(c["cell"]["method"])):
        method = cell["cell"]["method"]
        lines.append(row(method, cell["mix"], cell["train_seconds"]))
        if "dart_history" in cell:
            traces = ", ".join(f"{h['noise_trace']:.2g}" for h in cell["dart_history"])
            notes.append(f"{method}'s tr Sigma per round: {traces} (raw action units squared).")
        if "morel" in cell:
            m = cell["morel"]
            notes.append(
                f"{method}: pessimistic-MDP return {m.get('model_return', float('nan')):.0f}, "
                f"halt rate {m.get('halt_rate', float('nan')):.2f} over PPO's last episodes, "
                f"USAD threshold {m['threshold']:.3g}."
            )
    return [*lines, "", *(f"- {note}" for note in notes)]


def _fmt(values: list[float]) -> str:
    """mean ± std over seeds (ddof 1), or the single value."""
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}"


FINDINGS = """\
## Findings (Intersection)

Paired per seed (same demos, same evaluation episodes), method minus BC, case 1 / case 2:

- **MOReL beats BC and DeCIL on every seed**: +1.51, +1.09, +0.42 / +2.17, +0.76, +0.36 over
  BC; +0.80 / +0.94 over DeCIL on average. It is the only method above the stochastic
  expert's mean on case 1 (15.24 vs 15.17): PPO optimizes the cost itself, which the
  Boltzmann demonstrator only approximates. Caveats: it uses the demos' rewards, which the
  imitation methods do not see, and on seed 2 its pessimistic MDP halted in 46% of PPO's
  episodes (threshold 0.036, the tightest of the three) and it only tied BC (+0.42 / +0.36).
  The learned reward and the known `intersection_step_cost` give the same returns (15.24 vs
  15.16), so the reward model is not the bottleneck on this task. It is also the cheapest
  method to train here (12-16 s: 300-step model and BC fits, 20480 PPO steps).
- **The paper's MOReL row is not reproduced in its ranking**: the paper has MOReL at 10 demos
  below its BC (11.64 vs 11.89); ours is above ours (15.24 vs 14.23). Our returns are higher
  for every method (our BC 14.23 vs the paper's 11.89; same env and demonstrator, other seeds
  and networks), and the paper's MOReL implementation is not in the authors' code (spec 2.8),
  so its settings are unknown.
- **DART ties BC on case 1 and wins on case 2**: -0.41, +0.06, +0.43 / +1.05, +0.42, +1.49.
  Case 2 (the human ignores the robot) is the shifted test; a plausible reason (not
  measured) is that the noise-injected episodes cover more of the states the robot reaches
  there. With the held-out estimate, tr Sigma was
  0.3-1.2 (std 0.4-0.8 per action dim on a [-1, 1] action): the BC learner's error on unseen
  expert states is mostly the Boltzmann expert's own label noise, so DART injects a lot of
  noise (seed 0: the 2-episode mean return of the collecting expert was 11.9 without noise,
  9.0-12.0 with it).
- **Where DART loses**: a fixed small noise (`alpha=2`, tr Sigma 0.1) is worse than BC on
  average (-0.39 / -0.05; seed 0: -1.65 / -0.96). DART with a DeCIL learner is no better than
  DeCIL (+0.03 / +0.46 on average, two seeds of three worse) and costs 3.5x DeCIL's time
  (5 retrainings). The literal reading of the paper's Sigma update (the retrained learner's
  error on its own training states) gave tr Sigma ~1e-5 here, i.e. no noise and no DART at
  all; hence the held-out default (`noise_estimate`).
- Seeds: 3 are few; the per-seed SEM over 200 episodes is ~0.4, and BC's seed-to-seed std is
  0.43 / 1.00, so only the MOReL-vs-BC and the DART-vs-BC case-2 differences, positive on all
  three seeds, are more than noise.

## Findings (MetaWorld, DART and MOReL, seed 0)

- **DART ties BC on all three tasks** with the same 4000 labels, at ~4-7x the training time (4
  retrainings; 479-857 s of training, up to 1203 s per cell with its evaluations, on a shared
  machine). Clean / mix 0.03: drawer-close 4237 / 3600 vs
  BC 4239 / 3583; button-press-topdown 3547 / 3504 vs 3597 / 3463; coffee-pull 3152 / 152 vs
  2834 / 42 (coffee-pull's +318 clean is 0.83 vs 0.67 success over 30 episodes, one seed: not
  more than noise). Both collapse at 0.1 wherever BC does.
- **DART hardly injects noise on MetaWorld**: the scripted expert is deterministic and smooth,
  so even the held-out error of BC trained on 2 demos gives tr Sigma ~1e-5 in the first
  rounds (0.16-0.82 only in the last). Where the learner's error on expert states is ~0, DART
  has nothing to inject, and its data is BC's.
- **MOReL runs on MetaWorld (2-6 min of training) but does not work there with the defaults
  that work on Intersection**, and we did not tune it. Clean return (success): drawer-close
  4124 (0.73) vs BC 4239 (1.00); button-press-topdown 948 (0.03) vs 3597 (0.90); coffee-pull
  179 (0.07) vs 2834 (0.67). Why: USAD never halts. The largest ensemble disagreement on
  the demos is 3e-4 to 5e-4 (normalized units; 0.04 on
  Intersection), and PPO's episodes in the pessimistic MDP ended in HALT 0% of the time, so
  there is no pessimism and PPO (20480 steps from the BC initialization) follows the learned
  model's errors away from the demos. Fitting the models and the BC initialization for 6000
  steps (BC's budget; MOReL-fit6000, drawer-close only) made it worse (491, 0.17): a tighter
  ensemble (threshold 4e-5) still never halted.
- Not run: more seeds, DART and MOReL under the Gaussian sweep of `robustness`, and MOReL
  with a tuned threshold or PPO budget on MetaWorld.
"""


def write_report(out: Path) -> None:
    """``dart_morel.md`` beside ``out`` from the cells in ``out``."""
    cells = load_cells(out)
    metaworld = [c for c in cells if c["cell"]["task"] != TASK]
    cells = [c for c in cells if c["cell"]["task"] == TASK]
    if not cells and not metaworld:
        print("no finished cells yet")
        return
    by_method: dict[str, list[dict[str, Any]]] = {}
    for cell in cells:
        by_method.setdefault(cell["cell"]["method"], []).append(cell)
    lines = [
        "# DART and MOReL on Intersection (10 demos)",
        "",
        "Generated by `python -m benchmarks.dart_morel report` from "
        f"`{out.name}/`. Return = -cost (higher is better), mean ± std over seeds of "
        f"each seed's mean over {EVAL_EPISODES} evaluation episodes (seeded from {EVAL_SEED}); "
        "the per-seed SEM over episodes is ~0.4. Demos of seed s: the expert episodes seeded "
        "100·s to 100·s + 9. Every method has its package defaults (each cell's JSON records "
        "the commit). DART: 2 of those demos, then 4 rounds x 2 noise-injected expert episodes "
        "(200 expert labels, as the others), BC learner; DART-alpha2: the same with Sigma "
        "rescaled to trace 2/20 = 0.1; DART-DeCIL: a DeCIL learner; MOReL: learned reward; "
        "MOReL-known-reward: `reward='intersection'`. Training time: wall seconds on one CPU "
        "thread of a shared 2-core machine (other jobs ran beside it, so times are upper "
        "bounds).",
        "",
        *legacy_lines([*cells, *metaworld]),
        *md_head("method", "case 1", "case 2", "seeds", "labels", "train time (s)"),
    ]
    for method in METHODS:
        group = by_method.get(method, [])
        if not group:
            continue
        row = [method]
        for case in CASES:
            row.append(_fmt([c["results"][case]["mean"] for c in group]))
        row += [
            str(len(group)),
            str(group[0]["labels"]),
            "-" if method == "expert" else f"{np.mean([c['train_seconds'] for c in group]):.0f}",
        ]
        lines.append(md_row(*row))
    lines += [
        "",
        "The paper's rows at 10 demos (its own runs; different seeds and demos, so compare the "
        "ranking, not the values):",
        "",
        *md_head("method", "case 1", "case 2"),
        *(md_row(m, PAPER["case 1"][m], PAPER["case 2"][m]) for m in ("BC", "DeCIL", "MOReL")),
        "",
        "The paper's MOReL row, case 1, by number of demos: "
        + ", ".join(f"{n}: {v:.2f}" for n, v in PAPER_MOREL_CASE1.items())
        + ".",
        "",
        "Per seed (case 1 / case 2):",
        "",
    ]
    for method in METHODS:
        for cell in sorted(by_method.get(method, []), key=lambda c: c["cell"]["seed"]):
            r = cell["results"]
            extra = ""
            if "morel" in cell:
                m = cell["morel"]
                extra = (
                    f"; pessimistic-MDP return {m.get('model_return', float('nan')):.2f}, halt "
                    f"rate {m.get('halt_rate', float('nan')):.2f}, USAD threshold "
                    f"{m['threshold']:.3f}"
                )
            if "dart_history" in cell:
                traces = ", ".join(f"{h['noise_trace']:.3f}" for h in cell["dart_history"])
                extra = f"; tr Sigma per round {traces}"
            lines.append(
                f"- {method} seed {cell['cell']['seed']}: {r['case 1']['mean']:.2f} ± "
                f"{r['case 1']['sem']:.2f} / {r['case 2']['mean']:.2f} ± {r['case 2']['sem']:.2f}"
                f" (SEM over episodes), {cell['train_seconds']:.0f} s{extra}"
            )
    for task in METAWORLD_TASKS:
        task_cells = [c for c in metaworld if c["cell"]["task"] == task]
        if task_cells:
            lines += ["", *_metaworld_lines(task, task_cells)]
    lines += ["", FINDINGS]
    path = out.parent / "dart_morel.md"
    path.write_text("\n".join(lines))
    print(f"wrote {path} ({len(cells) + len(metaworld)} cells)")


def _seed(text: str) -> int:
    """A ``--seeds`` entry: an int >= 0."""
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"seeds are ints >= 0, got {text!r}")
    return int(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument(
        "--methods",
        nargs="*",
        default=None,
        choices=sorted({*METHODS, *METAWORLD_METHODS}),
        help=f"default: {' '.join(METHODS)}; with --metaworld {' '.join(METAWORLD_METHODS)}",
    )
    run.add_argument("--seeds", nargs="+", type=_seed, default=[0, 1, 2])
    run.add_argument("--out", default=None, help="cell folder (default results/dart_morel)")
    run.add_argument("--quick", action="store_true", help="tiny budgets, seed 0, 10 episodes")
    add_allow_dirty(run)
    run.add_argument(
        "--metaworld",
        nargs="*",
        default=None,
        choices=METAWORLD_TASKS,
        help="DART and MOReL on these MetaWorld tasks (none named: all three)",
    )
    run.add_argument("--data-dir", default=str(DATA_DIR), help="MetaWorld demo cache")
    report = sub.add_parser("report")
    report.add_argument("--out", default=str(OUT))
    args = parser.parse_args()
    out = Path(args.out or (QUICK_OUT if getattr(args, "quick", False) else OUT))
    if args.command == "run" and args.metaworld is not None:
        tasks = args.metaworld or METAWORLD_TASKS
        methods = args.methods or METAWORLD_METHODS
        if not set(methods) <= set(METAWORLD_METHODS):
            parser.error(f"with --metaworld, --methods must be among {METAWORLD_METHODS}")
        cells = [Cell(task, method, "standard", 0) for task in tasks for method in methods]
        run = functools.partial(run_metaworld_cell, quick=args.quick, data_dir=Path(args.data_dir))
    elif args.command == "run":
        methods = args.methods or METHODS
        if not set(methods) <= set(METHODS):
            parser.error(f"--methods must be among {METHODS} (without --metaworld)")
        seeds = [0] if args.quick else args.seeds
        cells = [
            Cell(TASK, method, "standard", seed)
            for seed in seeds
            for method in methods
            if method != "expert" or seed == seeds[0]
        ]
        run = functools.partial(run_cell, quick=args.quick)
    if args.command == "run":
        check_run_target(parser, out, OUT, args.quick, out, dirty_allowed(args))
        run_cells(cells, run, out, allow_dirty=dirty_allowed(args))
    write_report(out)


if __name__ == "__main__":
    main()
