"""DeCIL vs BC on MetaWorld under observation + action noise, resumable.

Trains each (task, method, normalization, seed) cell once, evaluates its final weights (no
checkpoint selection on the test env) at every noise level, and stores the cell as JSON under
``--out``/cells; a rerun skips finished cells. ``report`` turns the cells into
``metaworld_noise.md`` + ``.csv`` + one PNG per task.

    python benchmarks/metaworld_noise.py run [--workers 2]      # the full study (hours)
    python benchmarks/metaworld_noise.py run --quick            # smoke test (< 3 min)
    python benchmarks/metaworld_noise.py report

Protocol (spec 1.9, 3.2): 10 scripted-expert demos per seed, 8 train / 2 validation by
episode; paper hyperparameters per task (lr 4e-4, wd 1e-5, batch 1024, 1500 epochs; DeCIL
sigma 0.005 and w per task, non-residual denoiser); noise ``mode="mix"`` on observations and
actions with the same level; 30 episodes of 500 steps per cell and level; 3 seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_OUT = RESULTS / "metaworld_noise"
DATA_DIR = Path(__file__).resolve().parent / "data"  # demo cache (not committed)
NOTES = "metaworld_noise_notes.md"  # hand-written findings, included in the report
TASKS = ("drawer-close-v3", "button-press-topdown-v3", "coffee-pull-v3")
# spec 1.9: w = action_loss_weight_denoising, sigma = state_noise_multiplier (what the code used)
PAPER_DECIL = {
    "drawer-close-v3": {"noise_std": 0.005, "action_loss_weight": 0.057},
    "button-press-topdown-v3": {"noise_std": 0.005, "action_loss_weight": 0.1},
    "coffee-pull-v3": {"noise_std": 0.005, "action_loss_weight": 0.635},
}
NORMALIZATIONS = ("standard", "paper", "paper-jittered")
JITTER_STD = 1e-6
PAPER_LEVELS = (0.0, 1e-4, 5e-4, 1e-3, 2e-3)
EXTENDED_LEVELS = PAPER_LEVELS + (3e-3, 1e-2, 3e-2, 1e-1, 3e-1)
GAUSSIAN_FRACTIONS = (0.03, 0.1, 0.3, 1.0)
SIGMA_SWEEP = (0.005, 0.02, 0.05, 0.1, 0.2, 0.5)
SIGMA_LEVELS = (0.0, 1e-2, 3e-2, 1e-1)
# spec 6.3, the paper's MetaWorld tables (v2 tasks), mean return at levels PAPER_LEVELS
PAPER_TABLE = {
    "button-press-topdown-v3": {
        "BC": (3317.14, 2885.76, 1354.32, 1328.66, 1266.32),
        "NoisyBC": (3351.12, 2776.01, 1794.61, 1328.66, 1286.66),
        "StableBC": (3130.40, 2659.39, 1346.83, 1324.38, 1249.40),
        "DiffusionPolicy": (3368.96, 3132.42, 1475.48, 1249.69, 949.99),
        "DeCIL": (2984.29, 2971.87, 2631.77, 2587.67, 1861.50),
    },
    "drawer-close-v3": {
        "BC": (4252.74, 4198.97, 3922.38, 2123.60, 823.97),
        "NoisyBC": (4247.52, 4220.98, 3752.87, 2211.37, 1069.17),
        "StableBC": (4247.52, 4192.03, 3925.91, 2210.85, 926.93),
        "DiffusionPolicy": (4274.45, 3483.40, 1234.80, 10.57, 241.71),
        "DeCIL": (4378.22, 4405.43, 4385.55, 4327.15, 4001.51),
    },
    "coffee-pull-v3": {
        "BC": (2764.80, 2811.66, 2791.77, 2642.91, 2501.68),
        "NoisyBC": (3011.88, 2655.03, 2761.44, 2727.19, 2444.51),
        "StableBC": (2655.21, 2548.58, 2785.44, 2702.67, 2392.49),
        "DeCIL": (2150.10, 1818.01, 2624.15, 2213.34, 2365.90),
    },
}


@dataclass(frozen=True)
class Cell:
    """One training run and its evaluations."""

    task: str
    method: str  # a name in METHODS, or "DeCIL-sigma" (DeCIL defaults with a swept sigma)
    normalization: str  # "standard" | "paper" | "paper-jittered" (see jitter_dead_dims)
    seed: int
    sigma: float | None = None

    @property
    def name(self) -> str:
        sigma = "" if self.sigma is None else f"__sigma{self.sigma:g}"
        return f"{self.task}__{self.method}__{self.normalization}__s{self.seed}{sigma}"


METHODS = (
    "BC",
    "DeCIL",
    "NoisyBC",
    "JointBC",
    "StableBC",
    "StableBC-full",
    "DiffusionPolicy",
    "DiffusionPolicy-3x",
)
"""DeCIL runs with the paper's per-task settings, the baselines with their package defaults.
StableBC is the learned-dynamics form penalizing the closed-loop block on the dims the action
drives (hand xyz and gripper, HAND_DIMS); StableBC-full penalizes the full 39 x 39 closed loop.
DiffusionPolicy-3x trains 3x longer than every other method (4500 epochs; the authors' config
has 5000 diffusion epochs): at the shared budget it fails clean coffee-pull
(``benchmarks/diffusion_check.py``)."""

EPOCH_FACTOR = {"DiffusionPolicy-3x": 3}

HAND_DIMS = [0, 1, 2, 3]
"""MetaWorld observation dims the action moves: the hand's xyz and the gripper opening."""


def plan(
    tasks: tuple[str, ...],
    seeds: tuple[int, ...],
    sigma_sweep: bool,
    methods: tuple[str, ...] = ("BC", "DeCIL"),
    normalizations: tuple[str, ...] = NORMALIZATIONS,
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
    first_seed = [cell for cell in main if cell.seed == seeds[0]]
    sweep = [
        Cell(task, "DeCIL-sigma", "standard", seeds[0], sigma)
        for task in tasks
        for sigma in SIGMA_SWEEP
    ]
    return (
        first_seed
        + (sweep if sigma_sweep else [])
        + [cell for cell in main if cell.seed != seeds[0]]
    )


def jitter_dead_dims(train: Any, val: Any, seed: int, std: float = JITTER_STD) -> tuple[Any, Any]:
    """Add N(0, std) to the observation dims that are exactly constant in the demos.

    Our v3 demos have exactly constant padded dims; on those, Adam's L2 term drives the
    first-layer weights to 0 and the paper's ``std + 1e-8`` normalization stops mattering.
    Near-constant dims (std ~1e-6, like float jitter) keep O(1) normalized inputs with real
    gradients, which is the condition under which the paper's BC collapses
    (``benchmarks/results/metaworld_noise_notes.md``). The env is not changed.
    """
    from sb3_decil import Demos

    dead = np.flatnonzero(np.concatenate([train.states(), val.states()]).std(axis=0) < 1e-6)
    rng = np.random.default_rng([seed, 0x6A17])

    def jitter(demos: Any) -> Any:
        def noisy(x: np.ndarray) -> np.ndarray:
            out = x.astype(np.float64)
            out[:, dead] += std * rng.normal(size=(len(x), len(dead)))
            return out.astype(np.float32)

        return Demos.from_arrays(
            noisy(demos.observations),
            demos.actions,
            noisy(demos.next_observations),
            demos.episode_index,
        )

    return jitter(train), jitter(val)


def make_policy(cell: Cell, observation_space, action_space):
    import sb3_decil

    common = {
        "normalization": "paper" if cell.normalization == "paper-jittered" else cell.normalization,
        "seed": cell.seed,
        "learning_rate": 4e-4,
        "weight_decay": 1e-5,
    }
    if cell.method == "DeCIL":  # the paper's per-task settings, non-residual denoiser
        return sb3_decil.DeCIL(
            observation_space, action_space, residual=False, **PAPER_DECIL[cell.task], **common
        )
    if cell.method == "DeCIL-sigma":
        return sb3_decil.DeCIL(observation_space, action_space, noise_std=cell.sigma, **common)
    if cell.method.startswith("StableBC"):  # no known dynamics on MetaWorld: our learned form
        # A training step with 32 penalized rows per batch costs ~80 ms (hand block) and ~204
        # ms (full 39 x 39) on one loaded CPU thread, vs ~27 ms for BC; 32 rows keeps a run
        # near 10 min and still penalizes 192k states over training.
        controlled = None if cell.method == "StableBC-full" else HAND_DIMS
        return sb3_decil.StableBC(
            observation_space,
            action_space,
            dynamics="learned",
            controlled_dims=controlled,
            penalty_rows=32,
            **common,
        )
    if cell.method == "DiffusionPolicy-3x":  # package defaults; only its budget differs
        return sb3_decil.DiffusionPolicy(observation_space, action_space, **common)
    return getattr(sb3_decil, cell.method)(observation_space, action_space, **common)


def prepare_cell(cell: Cell, quick: bool, data_dir: Path) -> tuple[Any, Any, Any]:
    """(train demos, validation demos, untrained policy) of ``cell``: 10 demos split 8 / 2 by
    episode (3 split 2 / 1 when ``quick``), jittered for ``"paper-jittered"``."""
    from sb3_decil.envs.metaworld import collect_metaworld_demos, make_metaworld_env

    demos = collect_metaworld_demos(
        cell.task, n_episodes=3 if quick else 10, seed=cell.seed, data_dir=data_dir
    )
    train, val = demos.split(val_episodes=1 if quick else 2)
    if cell.normalization == "paper-jittered":
        train, val = jitter_dead_dims(train, val, seed=cell.seed)
    env = make_metaworld_env(cell.task, seed=cell.seed)
    policy = make_policy(cell, env.observation_space, env.action_space)
    env.close()
    return train, val, policy


def run_cell(cell: Cell, out: Path, quick: bool, data_dir: Path) -> dict[str, Any]:
    """Train and evaluate one cell; write ``out/cells/<name>.json`` atomically."""
    import torch

    from sb3_decil.checkpoint import atomic_write
    from sb3_decil.envs.metaworld import make_metaworld_env
    from sb3_decil.evaluation import evaluate_under_noise

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    n_epochs, n_episodes = (20, 3) if quick else (1500, 30)
    n_epochs *= EPOCH_FACTOR.get(cell.method, 1)
    train, val, policy = prepare_cell(cell, quick, data_dir)
    start = time.perf_counter()
    log = policy.learn_from_demos(train, n_epochs=n_epochs, val_demos=val)
    train_s = time.perf_counter() - start

    def make_env(seed: int):
        return make_metaworld_env(cell.task, seed=seed)

    eval_seed = 100_000 + 1_000 * cell.seed
    sweeps: dict[str, Any] = {}
    if cell.method == "DeCIL-sigma":
        sweeps["mix"] = SIGMA_LEVELS
    elif cell.normalization in ("paper", "paper-jittered"):
        sweeps["mix"] = PAPER_LEVELS
    else:
        sweeps["mix"] = EXTENDED_LEVELS
        sweeps["gaussian"] = GAUSSIAN_FRACTIONS
    if quick:
        sweeps = {mode: levels[:2] for mode, levels in sweeps.items()}
    evaluations = {}
    for mode, levels in sweeps.items():
        extra = {}
        if mode == "gaussian":  # fractions of each dim's demo std
            extra = {
                "obs_std": train.observations.std(axis=0),
                "act_std": train.actions.std(axis=0),
            }
        rows = evaluate_under_noise(
            policy,
            make_env,
            levels,
            n_episodes=n_episodes,
            seed=eval_seed,
            obs_mode=mode,
            act_mode=mode,
            **extra,
        )
        evaluations[mode] = [asdict(row) for row in rows]
    result = {
        "cell": asdict(cell),
        "train_seconds": train_s,
        "n_train_transitions": len(train),
        "final_log": log[-1],
        "evaluations": evaluations,
    }
    path = out / "cells" / f"{cell.name}.json"
    atomic_write(path, lambda handle: handle.write(json.dumps(result, indent=1).encode()))
    return result


def _run_cell_job(args: tuple[Cell, Path, bool, Path]) -> str:
    cell, out, quick, data_dir = args
    start = time.perf_counter()
    run_cell(cell, out, quick, data_dir)
    return f"{cell.name}: {time.perf_counter() - start:.0f} s"


def cmd_run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    tasks = TASKS[:1] if args.quick else tuple(args.tasks)
    seeds = (0,) if args.quick else tuple(range(args.seeds))
    sigma_sweep = not args.quick and not args.no_sigma_sweep
    cells = plan(
        tasks,
        seeds,
        sigma_sweep=sigma_sweep,
        methods=tuple(args.methods),
        normalizations=tuple(args.normalizations),
    )
    todo = [c for c in cells if not (out / "cells" / f"{c.name}.json").exists()]
    print(f"{len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run", flush=True)
    jobs = [(cell, out, args.quick, Path(args.data_dir)) for cell in todo]
    if args.workers > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            for message in pool.imap_unordered(_run_cell_job, jobs):
                print(message, flush=True)
    else:
        for job in jobs:
            print(_run_cell_job(job), flush=True)
    if not args.no_report:
        write_report(out)


# ---------------------------------------------------------------------- report
def _load_cells(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]


def _aggregate(cells: list[dict[str, Any]]) -> dict[tuple, dict[str, float]]:
    """(task, method, normalization, sigma, mode, level) -> mean/std over seeds of the mean return."""
    groups: dict[tuple, list[dict[str, float]]] = {}
    for cell in cells:
        c = cell["cell"]
        for mode, rows in cell["evaluations"].items():
            for row in rows:
                key = (c["task"], c["method"], c["normalization"], c["sigma"], mode, row["level"])
                groups.setdefault(key, []).append(row)
    table = {}
    for key, rows in groups.items():
        returns = np.array([r["mean_return"] for r in rows])
        table[key] = {
            "mean": float(returns.mean()),
            "std_seeds": float(returns.std()) if len(rows) > 1 else float("nan"),
            "sem_episodes": float(np.mean([r["sem_return"] for r in rows])),
            "success_final": float(np.mean([r["success_final"] for r in rows])),
            "success_any": float(np.mean([r["success_any"] for r in rows])),
            "n_seeds": len(rows),
        }
    return table


def _methods(table: dict, task: str) -> list[str]:
    """The methods of METHODS that have results for ``task``, in METHODS order."""
    present = {key[1] for key in table if key[0] == task}
    return [method for method in METHODS if method in present]


def _fmt(entry: dict[str, float] | None) -> str:
    if entry is None:
        return "–"
    spread = entry["std_seeds"] if entry["n_seeds"] > 1 else entry["sem_episodes"]
    return (
        f"{entry['mean']:.0f} ± {spread:.0f} ({entry['success_final']:.2f}; n={entry['n_seeds']})"
    )


def _row(label: str, table: dict, task: str, method: str, norm: str, sigma, mode, levels) -> str:
    """One markdown row: ``label`` then the formatted entry of each level."""
    entries = (_fmt(table.get((task, method, norm, sigma, mode, lv))) for lv in levels)
    return f"| {label} | " + " | ".join(entries) + " |"


def _mean(table: dict, *key: Any) -> float | None:
    entry = table.get(key)
    return None if entry is None else entry["mean"]


def summary_lines(table: dict, tasks: list[str]) -> list[str]:
    """The tables that answer the study's questions, computed from the aggregated cells:
    the fraction of the clean return kept at the paper's largest level, where each method
    breaks under a sane normalization, and the sigma sweep's score per sigma."""
    top = PAPER_LEVELS[-1]
    lines = [
        "## Summary",
        "",
        f"### Fraction of the clean return kept at the paper's largest level ({top:g}, mix)",
        "",
        "| task | method | paper (v2) | paper norm. | paper norm. + jitter | standard norm. |",
        "|---|---|---|---|---|---|",
    ]

    def kept(task: str, method: str, norm: str) -> str:
        clean = _mean(table, task, method, norm, None, "mix", 0.0)
        noisy = _mean(table, task, method, norm, None, "mix", top)
        return "–" if clean is None or noisy is None else f"{noisy / clean:.2f}"

    for task in tasks:
        for method in _methods(table, task):
            paper = PAPER_TABLE.get(task, {}).get(method)
            paper_kept = "–" if paper is None else f"{paper[-1] / paper[0]:.2f}"
            lines.append(
                f"| {task} | {method} | {paper_kept} | "
                + " | ".join(kept(task, method, n) for n in ("paper", "paper-jittered", "standard"))
                + " |"
            )
    lines += [
        "",
        "### Where each method breaks (standard normalization, mix noise)",
        "",
        "First level whose mean return is below half of the clean return (`>` = never, up to "
        f"{EXTENDED_LEVELS[-1]:g}).",
        "",
        "| task | method | clean return | breaks at |",
        "|---|---|---|---|",
    ]
    for task in tasks:
        for method in _methods(table, task):
            clean = _mean(table, task, method, "standard", None, "mix", 0.0)
            if clean is None:
                continue
            returns = [
                (lv, _mean(table, task, method, "standard", None, "mix", lv))
                for lv in EXTENDED_LEVELS
            ]
            broken = [lv for lv, r in returns if r is not None and r < clean / 2]
            breaks = f"{broken[0]:g}" if broken else f"> {EXTENDED_LEVELS[-1]:g}"
            lines.append(f"| {task} | {method} | {clean:.0f} | {breaks} |")
    sigma_scores = sigma_sweep_scores(table, tasks)
    if sigma_scores:
        lines += [
            "",
            "### DeCIL sigma sweep score",
            "",
            "Score: mean over tasks and the levels "
            + ", ".join(f"{lv:g}" for lv in SIGMA_LEVELS[1:])
            + " of the return divided by the task's best clean return in the sweep (1.0 = no "
            "loss under noise). Only sigmas run on every task are ranked.",
            "",
            "| sigma | score under noise ± SE (episodes) | clean score |",
            "|---|---|---|",
        ]
        for sigma, (score, se, clean) in sorted(sigma_scores.items()):
            lines.append(f"| {sigma:g} | {score:.3f} ± {se:.3f} | {clean:.3f} |")
        for method, label in (("BC", "BC"), ("DeCIL", "DeCIL, paper settings")):
            for score, se, clean in sigma_sweep_scores(table, tasks, method).values():
                lines.append(f"| {label} (all its seeds) | {score:.3f} ± {se:.3f} | {clean:.3f} |")
    return lines + [""]


def sigma_sweep_scores(
    table: dict, tasks: list[str], method: str = "DeCIL-sigma"
) -> dict[float | None, tuple[float, float]]:
    """sigma -> (noisy score, its standard error from the episode SEMs, clean score) of the
    DeCIL-sigma cells, for the sigmas that were run on every task that has sweep cells (see
    :func:`summary_lines`). With another
    ``method`` (e.g. ``"BC"``), its standard-normalization cells scored the same way, keyed
    ``None``."""
    sweep_tasks = [t for t in tasks if any(k[:2] == (t, "DeCIL-sigma") for k in table)]
    scores = {}
    for sigma in SIGMA_SWEEP if method == "DeCIL-sigma" else (None,):
        noisy, noisy_sem, clean = [], [], []
        for task in sweep_tasks:
            best = max(
                v["mean"]
                for k, v in table.items()
                if k[:2] == (task, "DeCIL-sigma") and k[5] == 0.0
            )
            entries = [
                table.get((task, method, "standard", sigma, "mix", lv)) for lv in SIGMA_LEVELS
            ]
            if any(e is None for e in entries):
                break
            clean.append(entries[0]["mean"] / best)
            noisy += [e["mean"] / best for e in entries[1:]]
            noisy_sem += [e["sem_episodes"] / best for e in entries[1:]]
        else:
            if sweep_tasks:
                se = float(np.sqrt(np.sum(np.square(noisy_sem))) / len(noisy))
                scores[sigma] = (float(np.mean(noisy)), se, float(np.mean(clean)))
    return scores


def write_report(out: Path) -> None:
    """Write metaworld_noise.md/.csv and a reward-vs-noise PNG per task from the cells in
    ``out/cells``; into ``benchmarks/results/`` for the default ``out``, else into ``out``."""
    report_dir = RESULTS if out.resolve() == DEFAULT_OUT.resolve() else out
    cells = _load_cells(out)
    if not cells:
        print("no finished cells yet")
        return
    table = _aggregate(cells)
    tasks = sorted({k[0] for k in table})
    lines = [
        "# MetaWorld under observation + action noise",
        "",
        "Generated by `python benchmarks/metaworld_noise.py report` from the finished cells in "
        "`cells/`. Each entry: mean return over seeds ± std over seeds (episode SEM when only one "
        "seed), then (final-step success rate; number of seeds). Final weights, no checkpoint "
        "selection. MetaWorld **v3** tasks with our scripted-expert demos, not the paper's v2 "
        "CCIL pickles.",
        "",
    ]
    notes = report_dir / NOTES
    if notes.exists():  # the hand-written findings, one heading level down
        lines += [
            ("#" + line if line.startswith("#") else line)
            for line in notes.read_text().splitlines()
        ]
        lines += ["", f"(Section above: `{NOTES}`; the tables below are generated.)", ""]
    csv = [
        "task,method,normalization,sigma,mode,level,mean_return,std_seeds,sem_episodes,success_final,success_any,n_seeds"
    ]
    for key, entry in sorted(table.items(), key=lambda kv: tuple(str(x) for x in kv[0])):
        csv.append(
            ",".join(str(x) for x in key)
            + ","
            + ",".join(
                f"{entry[k]:.6g}"
                for k in (
                    "mean",
                    "std_seeds",
                    "sem_episodes",
                    "success_final",
                    "success_any",
                    "n_seeds",
                )
            )
        )
    lines += summary_lines(table, tasks)
    for task in tasks:
        lines += [f"## {task}", "", "### mix noise at the paper's levels", ""]
        lines += [
            "| method | normalization | " + " | ".join(f"{lv:g}" for lv in PAPER_LEVELS) + " |"
        ]
        lines += ["|---|---|" + "---|" * len(PAPER_LEVELS)]
        for method in _methods(table, task):
            for norm in ("paper", "paper-jittered", "standard"):
                lines.append(
                    _row(f"{method} | {norm}", table, task, method, norm, None, "mix", PAPER_LEVELS)
                )
            if method in PAPER_TABLE.get(task, {}):
                lines.append(
                    f"| {method} (paper, v2) | paper | "
                    + " | ".join(f"{v:.0f}" for v in PAPER_TABLE[task][method])
                    + " |"
                )
        extended = [lv for lv in EXTENDED_LEVELS if lv not in PAPER_LEVELS]
        lines += ["", "### mix noise beyond the paper's levels (standard normalization)", ""]
        lines += [
            "| method | " + " | ".join(f"{lv:g}" for lv in extended) + " |",
            "|---|" + "---|" * len(extended),
        ]
        for method in _methods(table, task):
            lines.append(_row(method, table, task, method, "standard", None, "mix", extended))
        lines += [
            "",
            "### gaussian noise, std = fraction × each dim's demo std (standard normalization)",
            "",
        ]
        lines += [
            "| method | " + " | ".join(f"{f:g}" for f in GAUSSIAN_FRACTIONS) + " |",
            "|---|" + "---|" * len(GAUSSIAN_FRACTIONS),
        ]
        for method in _methods(table, task):
            lines.append(
                _row(method, table, task, method, "standard", None, "gaussian", GAUSSIAN_FRACTIONS)
            )
        sigmas = sorted({k[3] for k in table if k[0] == task and k[1] == "DeCIL-sigma"})
        if sigmas:
            lines += [
                "",
                "### DeCIL sigma sweep (default settings, standard normalization, seed 0)",
                "",
            ]
            lines += [
                "| sigma | " + " | ".join(f"{lv:g}" for lv in SIGMA_LEVELS) + " |",
                "|---|" + "---|" * len(SIGMA_LEVELS),
            ]
            for method, label in (("BC", "BC"), ("DeCIL", "DeCIL, paper settings")):
                label = f"{label} (reference, all its seeds)"
                lines.append(
                    _row(label, table, task, method, "standard", None, "mix", SIGMA_LEVELS)
                )
            for sigma in sigmas:
                lines.append(
                    _row(
                        f"{sigma:g}",
                        table,
                        task,
                        "DeCIL-sigma",
                        "standard",
                        sigma,
                        "mix",
                        SIGMA_LEVELS,
                    )
                )
        lines.append("")
        _plot(task, table, report_dir / f"metaworld_noise_{task}.png")
    train_times = {}
    for cell in cells:
        train_times.setdefault(cell["cell"]["method"], []).append(cell["train_seconds"])
    lines += ["## Training time per run (1 CPU thread)", ""]
    lines += [
        f"- {m}: {np.mean(t):.0f} s mean over {len(t)} runs" for m, t in sorted(train_times.items())
    ]
    (report_dir / "metaworld_noise.md").write_text("\n".join(lines) + "\n")
    (report_dir / "metaworld_noise.csv").write_text("\n".join(csv) + "\n")
    print(f"wrote {report_dir / 'metaworld_noise.md'} ({len(cells)} cells)")


def _plot(task: str, table: dict, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    figure, axis = plt.subplots(figsize=(6, 3.5))
    for method in _methods(table, task):
        for norm, style in (("standard", "-"), ("paper", "--"), ("paper-jittered", ":")):
            points = sorted(
                (k[5], v) for k, v in table.items() if k[:5] == (task, method, norm, None, "mix")
            )
            if not points:
                continue
            xs = [max(p[0], 1e-5) for p in points]
            ys = [p[1]["mean"] for p in points]
            err = [0 if np.isnan(p[1]["std_seeds"]) else p[1]["std_seeds"] for p in points]
            axis.errorbar(
                xs,
                ys,
                yerr=err,
                linestyle=style,
                marker="o",
                capsize=2,
                label=f"{method} ({norm} norm.)",
            )
    axis.set_xscale("log")
    axis.set_xlabel("mix noise level (0 plotted at 1e-5)")
    axis.set_ylabel("return, mean ± std over seeds")
    axis.set_title(task)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("--out", default=str(DEFAULT_OUT))
    run.add_argument("--data-dir", default=str(DATA_DIR))
    run.add_argument("--tasks", nargs="*", default=list(TASKS))
    run.add_argument("--seeds", type=int, default=3)
    run.add_argument("--methods", nargs="*", default=["BC", "DeCIL"], choices=METHODS)
    run.add_argument(
        "--normalizations", nargs="*", default=list(NORMALIZATIONS), choices=NORMALIZATIONS
    )
    run.add_argument("--workers", type=int, default=1)
    run.add_argument(
        "--quick", action="store_true", help="1 task, 1 seed, 3 demos, 20 epochs, 3 episodes"
    )
    run.add_argument("--no-sigma-sweep", action="store_true")
    run.add_argument("--no-report", action="store_true")
    run.set_defaults(func=cmd_run)
    report = sub.add_parser("report")
    report.add_argument("--out", default=str(DEFAULT_OUT))
    report.set_defaults(func=lambda a: write_report(Path(a.out)))
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    args.func(args)


if __name__ == "__main__":
    main()
