"""Robustness to sensor and actuator noise: DeCIL's modes against the baselines a user tries first.

Each cell trains one method on one task and seed (10 expert demos) and evaluates its final
weights under the noise blocks of its group (:data:`GROUPS`), the expert under the same noise
as the reference row. Group ``iid``, the cell ``<task>__<method>__standard__s<seed>.json``:

- ``sensor``: i.i.d. Gaussian noise of ``k`` x each dim's demo std on observations only;
- ``actuator``: the same on actions only (``k`` x each action dim's demo std);
- ``mix``: the paper's protocol on observations and actions (``x <- (1 - n) x + n * sample``).

Group ``noniid``, a cell of its own under ``cells/noniid/`` (so that the cells stored before
it existed stay valid), with noise that is not i.i.d. on observations only:

- ``sensor-ou``: an Ornstein-Uhlenbeck drift of stationary std ``k`` x each dim's demo std and
  time constant :data:`sb3_decil.wrappers.DEFAULT_TIME_CONSTANT` steps (mode ``"ou"``);
- ``sensor-outliers``: each dim of a reading off by +-6 ``k`` x its demo std with probability
  3%, exact otherwise (mode ``"outliers"``).

    python -m benchmarks.robustness run [--tasks ...] [--methods ...] [--groups ...] [--seeds 3]
    python -m benchmarks.robustness run --quick --out /tmp/robustness   # smoke test (~1 min)
    python -m benchmarks.robustness report

Intersection (case 1, both cars' positions observed with noise) is evaluated on 200 episodes per
level, MetaWorld tasks on 30. Results: ``benchmarks/results/robustness.md`` + CSV + PNG.

Methods that differ only at run time train the same weights (BC+EMA0.5 is BC's training,
DeCIL-adaptive DeCIL's, DeCIL-adaptive-ctx0.2 DeCIL-filter's): run from a clean git checkout,
the first of them stores its weights under ``<out>/trained/`` (not committed) and the others
load them; each cell's ``trained_by`` names the method whose cell trained its weights.

The report adds the row DeCIL-adaptive-select (:data:`SELECTED`) from the choices that
``python -m benchmarks.context_noise_selection run`` stores for the same tasks and seeds.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    DATA_DIR,
    RESULTS,
    Cell,
    RunCell,
    Variant,
    clean_commit,
    load_cells,
    run_study,
    study_parser,
)
from benchmarks.report import Entry, Key, Series, aggregate, csv_lines, md_head, md_row, pyplot
from sb3_decil import (
    BC,
    DeCIL,
    Demos,
    DiffusionPolicy,
    IntersectionExpert,
    NoisyBC,
    RecurrentBC,
    load_policy,
)
from sb3_decil.envs import INTERSECTION_ID
from sb3_decil.evaluation import evaluate_under_noise
from sb3_decil.smoothing import FrameStack, ObservationEMA, stack_frames, stacked_space

DEFAULT_OUT = RESULTS / "robustness"
INTERSECTION = "intersection"
TASKS = (
    INTERSECTION,
    "drawer-close-v3",
    "button-press-topdown-v3",
    "coffee-pull-v3",
    "door-open-v3",
    "push-v3",
    "faucet-open-v3",
    "plate-slide-v3",
)
FRESH_TASKS = ("faucet-open-v3", "plate-slide-v3")
"""The MetaWorld tasks added in round 3, chosen (``robustness_notes.md``) before their first
cell ran, to check that a configuration chosen on the other tasks transfers; the report
judges the goal on them apart."""
BLOCKS = {
    "sensor": (0.0, 0.25, 0.5, 1.0, 2.0, 4.0),
    "actuator": (0.0, 0.25, 0.5, 1.0, 2.0, 4.0),
    "mix": (0.0, 2e-3, 1e-2, 3e-2, 1e-1),
    "sensor-ou": (0.0, 1.0, 2.0),
    "sensor-outliers": (0.0, 1.0, 2.0),
}
"""Noise levels of each block: std multipliers (sensor, actuator, sensor-ou, sensor-outliers)
or mix fractions; each block starts with the clean level 0, evaluated once per cell."""
GROUPS = {"iid": ("sensor", "actuator", "mix"), "noniid": ("sensor-ou", "sensor-outliers")}
"""The blocks each cell evaluates, by the cell's group."""
GOAL_BLOCKS = ("sensor", "sensor-ou", "sensor-outliers")
"""The blocks the goal is judged on, each on its own."""


@dataclass(frozen=True)
class StudyCell(Cell):
    """A :class:`Cell` of one group of :data:`GROUPS`; a ``noniid`` cell's file is
    ``noniid/<the iid cell's name>.json`` in the cell folder."""

    group: str = "iid"

    @property
    def name(self) -> str:
        return super().name if self.group == "iid" else f"{self.group}/{super().name}"


VARIANTS = {
    variant.name: variant
    for variant in (
        Variant("BC", BC),
        Variant("BC+EMA0.5", BC),
        Variant("BC-stack3", BC),
        Variant("NoisyBC", NoisyBC),
        Variant("NoisyBC-1.0", NoisyBC, {"noise_std": 1.0}),
        Variant(
            "NoisyBC-range",
            NoisyBC,
            {"noise_std": 0.1, "noise_std_max": 4.0, "clean_fraction": 0.2},
        ),
        Variant("RecurrentBC", RecurrentBC),
        Variant("DiffusionPolicy", DiffusionPolicy),
        Variant("DeCIL", DeCIL),
        Variant("DeCIL-filter", DeCIL, {"inference": "filter", "context_noise_std": 0.2}),
        Variant(
            "DeCIL-filter-range",
            DeCIL,
            {"inference": "filter", "noise_std_max": 2.0, "context_noise_std": 0.5},
        ),
        Variant("DeCIL-adaptive", DeCIL, {"inference": "adaptive_filter"}),
        Variant(
            "DeCIL-adaptive-ctx0.2",
            DeCIL,
            {"inference": "adaptive_filter", "context_noise_std": 0.2},
        ),
        Variant(
            "DeCIL-unrolled",
            DeCIL,
            {"inference": "adaptive_filter", "unroll": "adaptive_filter"},
        ),
    )
}
"""Trained methods: BC, BC behind a moving average of its observations, BC on its last 3
observations (frame stack), NoisyBC with its
default noise, with noise matched to k = 1 and over a range of levels (log-uniform in [0.1, 4]
x the demo spread, a fifth of the rows clean: it never knows the test level), RecurrentBC (its
defaults: a GRU over the last 10 observations, trained with the same noise range per window),
DiffusionPolicy, DeCIL as the paper runs it
(one step), DeCIL as a learned state filter (two training-noise settings), and DeCIL trained as
the paper trains it, run as the filter with the gain it sets from the noise it measures
(``inference="adaptive_filter"``: without noise it acts as the one-step policy does), also
trained as DeCIL-filter (context noise 0.2), and DeCIL trained through the adaptive filter as it
runs (``unroll="adaptive_filter"``: windows of 8 demo states under sensor noise of a random level
per window, the same range as NoisyBC-range's) and run with it."""
EVAL_WRAPPERS = {"BC+EMA0.5": functools.partial(ObservationEMA, alpha=0.5)}
FRAME_STACKS = {"BC-stack3": 3}
"""Methods trained on, and fed, stacked observations: name -> number of frames."""
SUMMARY_LEVELS = (1.0, 2.0)
"""Sensor levels the report shows side by side for every task, after the goal overview."""
EXPERT = "Expert"
METHODS = (EXPERT, *VARIANTS)
SELECTION_CHOICES = ("DeCIL-adaptive", "DeCIL-adaptive-ctx0.2")
"""The rows whose trainings (context noise 0 and 0.2) the SELECTED row chooses between."""
SELECTED = "DeCIL-adaptive-select"
"""A row of the report only, not a trained method: for each (task, seed), the cell of the
SELECTION_CHOICES row whose training :mod:`benchmarks.context_noise_selection`
chose from held-out demos, no rollout (the same weights and episodes as that cell)."""
REPORTED = (*METHODS, SELECTED)


def make_task_env(task: str) -> Callable[[int], Any]:
    """``make_env(seed)`` of a task: the env ``evaluate_under_noise`` builds per seed."""
    if task == INTERSECTION:
        import gymnasium as gym

        return lambda seed: gym.make(INTERSECTION_ID)
    from sb3_decil.envs.metaworld import make_metaworld_env

    return functools.partial(make_metaworld_env, task)


def demos_and_expert(task: str, seed: int, quick: bool) -> tuple[Demos, Any]:
    """10 (quick: 3) expert demos of ``seed`` on ``task``, and the task's scripted expert."""
    n_demos = 3 if quick else 10
    if task == INTERSECTION:
        env = make_task_env(task)(0)
        demos = Demos.collect(env, IntersectionExpert(), n_demos, seed=1_000 + seed)
        env.close()
        return demos, IntersectionExpert()
    from sb3_decil.envs.metaworld import collect_metaworld_demos, metaworld_expert

    demos = collect_metaworld_demos(task, n_demos, seed=seed, data_dir=DATA_DIR)
    return demos, metaworld_expert(task)


def task_spaces(task: str) -> tuple[Any, Any]:
    """``task``'s (observation space, action space)."""
    env = make_task_env(task)(0)
    env.close()
    return env.observation_space, env.action_space


def training_key(cell: Cell, quick: bool) -> str:
    """A name for what ``cell``'s training depends on: task, seed, policy class, keyword
    arguments but ``inference`` (DeCIL's run-time mode), frame stack and ``quick``. Cells with
    the same key train the same weights: BC+EMA0.5 is BC's training, DeCIL-adaptive DeCIL's,
    DeCIL-adaptive-ctx0.2 DeCIL-filter's."""
    variant = VARIANTS[cell.method]
    kwargs = {k: v for k, v in variant.kwargs.items() if k != "inference"}
    spec = [
        variant.policy.__name__,
        kwargs,
        variant.task_kwargs.get(cell.task, {}),
        variant.epoch_factor,
        FRAME_STACKS.get(cell.method),
        quick,
    ]
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]
    return f"{cell.task}__s{cell.seed}__{digest}"


def _train(
    cell: Cell, demos: Demos, spaces: tuple[Any, Any], quick: bool, trained_dir: Path | None
) -> tuple[Any, float, str]:
    """``cell``'s trained policy, the seconds its training took and the method whose cell
    trained it (``cell.method`` unless reused). With ``trained_dir``, the weights of an earlier
    cell with the same :func:`training_key`, trained at the same clean git commit, are loaded
    instead of trained again; new weights are stored there."""
    variant = VARIANTS[cell.method]
    commit = clean_commit()
    stored = None if trained_dir is None else trained_dir / training_key(cell, quick)
    if stored is not None and commit is not None:
        meta_path = stored.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        if meta.get("git_commit") == commit:
            policy = load_policy(stored.with_suffix(".safetensors"))
            if isinstance(policy, DeCIL):
                policy.set_inference(variant.kwargs.get("inference", "one_step"))
            return policy, meta["train_seconds"], meta["method"]
    n_frames = FRAME_STACKS.get(cell.method)
    observation_space, action_space = spaces
    if n_frames is not None:
        observation_space = stacked_space(observation_space, n_frames)
    policy = variant.build(cell, observation_space, action_space, seed=cell.seed)
    start = time.perf_counter()
    policy.learn_from_demos(
        demos if n_frames is None else stack_frames(demos, n_frames),
        n_epochs=20 if quick else None,
    )
    train_seconds = time.perf_counter() - start
    if stored is not None and commit is not None:
        stored.parent.mkdir(parents=True, exist_ok=True)
        policy.save(stored.with_suffix(".safetensors"))
        meta = {"git_commit": commit, "train_seconds": train_seconds, "method": cell.method}
        stored.with_suffix(".json").write_text(json.dumps(meta))
    return policy, train_seconds, cell.method


def noise_settings(demos: Demos) -> dict[str, dict[str, Any]]:
    """``evaluate_under_noise``'s noise keywords of each block: Gaussian noise of k x each dim's
    demo std on the observations only (sensor) or on the actions only (actuator), the paper's
    mix on both, and the drift and the outliers of k x each dim's demo std on the observations
    only (sensor-ou, sensor-outliers)."""
    obs_std, act_std = demos.states().std(axis=0), demos.actions.std(axis=0)
    gaussian = {"obs_mode": "gaussian", "act_mode": "gaussian"}
    return {
        "sensor": {**gaussian, "obs_std": obs_std, "act_std": np.zeros_like(act_std)},
        "actuator": {**gaussian, "obs_std": np.zeros_like(obs_std), "act_std": act_std},
        "mix": {"obs_mode": "mix", "act_mode": "mix"},
        "sensor-ou": {"obs_mode": "ou", "act_mode": None, "obs_std": obs_std},
        "sensor-outliers": {"obs_mode": "outliers", "act_mode": None, "obs_std": obs_std},
    }


def evaluate_blocks(
    policy: Any, cell: Cell, demos: Demos, quick: bool, blocks: tuple[str, ...] = tuple(BLOCKS)
) -> dict[str, list[dict[str, Any]]]:
    """``policy``'s rows (``NoiseEvalRow`` dicts) at every level of each of ``blocks``, on
    ``cell``'s task and seeded episodes: 200 per level on Intersection, 30 on MetaWorld (quick:
    3 and 2, at each block's first two levels)."""
    settings = noise_settings(demos)
    n_episodes = (3 if quick else 200) if cell.task == INTERSECTION else (2 if quick else 30)
    evaluations: dict[str, list[dict[str, Any]]] = {}
    for block in blocks:
        levels = BLOCKS[block][:2] if quick else BLOCKS[block]
        # Level 0 is the same evaluation in every block (no noise, the same seeded episodes):
        # the first block runs it, the others reuse its row.
        clean = next(iter(evaluations.values()), [])[:1]
        rows = evaluate_under_noise(
            policy,
            make_task_env(cell.task),
            levels[len(clean) :],
            n_episodes=n_episodes,
            seed=100_000 + 1_000 * cell.seed,
            **settings[block],
        )
        evaluations[block] = clean + [row.__dict__ for row in rows]
    return evaluations


def run_cell(cell: Cell, quick: bool = False, trained_dir: Path | None = None) -> dict[str, Any]:
    """Train ``cell.method`` on the cell's demos (none for the expert; with ``trained_dir``,
    shared trainings are reused: :func:`_train`), evaluate the blocks of the cell's group
    (a plain :class:`Cell`: ``iid``)."""
    demos, expert = demos_and_expert(cell.task, cell.seed, quick)
    spaces = task_spaces(cell.task)
    train_seconds, trained_by = 0.0, None
    if cell.method == EXPERT:
        policy = expert
    else:
        policy, train_seconds, trained_by = _train(cell, demos, spaces, quick, trained_dir)
        n_frames = FRAME_STACKS.get(cell.method)
        if n_frames is not None:
            policy = FrameStack(policy, n_frames, spaces[0])
        policy = EVAL_WRAPPERS.get(cell.method, lambda p: p)(policy)
    evaluations = evaluate_blocks(policy, cell, demos, quick, GROUPS[getattr(cell, "group", "iid")])
    return {
        "cell": cell.__dict__,
        "train_seconds": train_seconds,
        "trained_by": trained_by,
        "evaluations": evaluations,
    }


def plan(
    tasks: tuple[str, ...],
    methods: tuple[str, ...],
    seeds: int,
    groups: tuple[str, ...] = tuple(GROUPS),
) -> list[StudyCell]:
    """Every (task, method, seed, group) cell, seed-major so that a partial run covers every
    method; a method's groups in a row (the later ones load the first one's weights)."""
    return [
        StudyCell(task, method, "standard", seed, group=group)
        for seed in range(seeds)
        for task in tasks
        for method in methods
        for group in groups
    ]


# ---------------------------------------------------------------------- report
def _fmt(entry: Entry | None, with_success: bool) -> str:
    if entry is None:
        return "–"
    success = f" ({entry.success_final:.2f} / {entry.success_any:.2f})" if with_success else ""
    return f"{entry.mean_return:.2f} ± {entry.sem:.2f}{success}"


def goal_verdicts(
    table: dict[Key, Entry], task: str, methods: list[str], block: str = "sensor"
) -> dict[str, list[tuple[float, bool, str]]]:
    """The study's goal on ``block`` (one of :data:`GOAL_BLOCKS`) of ``task``, for each DeCIL
    configuration on its own (one configuration for all tasks, not the best per level): ``{configuration:
    [(level, met, verdict text), ...]}``. Clean (k = 0): within 2% of BC's return. Each noisy
    level: at least the best other method within 1 SEM, and > 2 SEM above BC where BC lost a
    quarter of its clean return. Levels without BC or another method are left out."""

    def at(method: str, level: float) -> Entry | None:
        return table.get(Key(task, method, "standard", None, block, level))

    others = [m for m in methods if not m.startswith("DeCIL") and m != EXPERT]
    bc_clean = at("BC", 0.0)
    verdicts: dict[str, list[tuple[float, bool, str]]] = {}
    for mode in (m for m in methods if m.startswith("DeCIL")):
        rows = verdicts.setdefault(mode, [])
        for level in BLOCKS[block]:
            ours, bc = at(mode, level), at("BC", level)
            rivals = [(m, at(m, level)) for m in others if at(m, level) is not None]
            if ours is None or not rivals or bc is None or bc_clean is None:
                continue
            if level == 0.0:
                met = ours.mean_return >= 0.98 * bc.mean_return
                text = (
                    f"{mode} {ours.mean_return:.2f}, BC {bc.mean_return:.2f}; "
                    "clean within 2% of BC: " + ("yes" if met else "**no**")
                )
                rows.append((level, met, text))
                continue
            rival, best = max(rivals, key=lambda x: x[1].mean_return)
            met = ours.mean_return >= best.mean_return - ours.sem
            parts = [
                f"{mode} {ours.mean_return:.2f}, best other {rival} {best.mean_return:.2f}",
                "at least the best other within 1 SEM: " + ("yes" if met else "**no**"),
            ]
            if bc.mean_return < 0.75 * bc_clean.mean_return:
                beats = (ours.mean_return - bc.mean_return) / max(ours.sem, 1e-9) > 2
                parts.append(
                    "BC lost > 25%; DeCIL beats BC by > 2 SEM: " + ("yes" if beats else "**no**")
                )
                met = met and beats
            rows.append((level, met, "; ".join(parts)))
    return verdicts


def goal_check(
    table: dict[Key, Entry], task: str, methods: list[str], block: str = "sensor"
) -> list[str]:
    """:func:`goal_verdicts` on ``block`` as report lines: one per configuration and level, then
    one per configuration with the levels met."""
    verdicts = goal_verdicts(table, task, methods, block)
    lines = [f"- k = {level:g}: {text}" for rows in verdicts.values() for level, _, text in rows]
    summary = [
        f"- **{mode}: goal met at {sum(met for _, met, _ in rows)} of {len(rows)} {block} levels**"
        for mode, rows in verdicts.items()
    ]
    return lines + summary


def goal_counts(
    table: dict[Key, Entry], tasks: list[str], block: str = "sensor"
) -> dict[str, tuple[int, int, list[str]]]:
    """Each DeCIL configuration's goal on ``block`` over every task of ``tasks``: ``{name: (pairs
    met, pairs checked, the pairs not met as "task k=level")}``."""
    counts: dict[str, tuple[int, int, list[str]]] = {}
    for task in tasks:
        methods = [m for m in REPORTED if any(k.task == task and k.method == m for k in table)]
        for mode, rows in goal_verdicts(table, task, methods, block).items():
            met, checked, failed = counts.get(mode, (0, 0, []))
            counts[mode] = (
                met + sum(ok for _, ok, _ in rows),
                checked + len(rows),
                failed + [f"{task} k={level:g}" for level, ok, _ in rows if not ok],
            )
    return counts


def best_fixed_configuration(counts: dict[str, tuple[int, int, list[str]]]) -> str | None:
    """The fixed configuration of :func:`goal_counts` that meets the goal at the most pairs,
    judged only among those with cells at every pair (fewer cells, fewer fails; SELECTED sets
    its training per task, so it is no fixed configuration); None when no pair is checked. Ties
    go to the first in :data:`REPORTED` order."""
    pairs = max((checked for _, checked, _ in counts.values()), default=0)
    complete = {
        mode: met
        for mode, (met, checked, _) in counts.items()
        if checked == pairs and mode != SELECTED
    }
    if pairs == 0 or not complete:
        return None
    return max(complete, key=complete.__getitem__)


def goal_overview(table: dict[Key, Entry], tasks: list[str], block: str = "sensor") -> list[str]:
    """One line per DeCIL configuration over every task of ``tasks``: the (task, level) pairs
    of ``block`` where the goal is met, and those where it is not."""
    counts = goal_counts(table, tasks, block)
    if not counts:
        return []
    pairs = max(checked for _, checked, _ in counts.values())
    if pairs == 0:
        return ["No (task, level) pair has BC's cells to check the goal against yet."]
    lines = [
        f"- **{mode}**"
        + (
            " (chooses its training per task from the demos: not in the verdict)"
            if mode == SELECTED
            else ""
        )
        + f": met at {met} of {checked} (task, level) pairs"
        + (f" (it has cells at {checked} of the {pairs} pairs only)" if checked < pairs else "")
        + (f"; not met at {', '.join(failed)}" if failed else "")
        for mode, (met, checked, failed) in counts.items()
        if checked
    ]
    absent = [mode for mode, (_, checked, _) in counts.items() if not checked]
    if absent:
        lines.append(f"- without cells in this block: {', '.join(absent)}")
    best = best_fixed_configuration(counts)
    winners = [
        mode
        for mode, (met, checked, _) in counts.items()
        if met == pairs and checked == pairs and mode != SELECTED
    ]
    verdict = (
        f"**The goal is met by {', '.join(winners)}** on every (task, level) pair stored."
        if winners
        else "**The goal is not met by any fixed configuration** with cells at every (task, "
        f"level) pair; {best} meets it at the most pairs ({counts[best][0]} of {pairs})."
    )
    return [verdict, "", *lines]


def top_counts(
    table: dict[Key, Entry], tasks: list[str], block: str = "sensor"
) -> dict[str, tuple[int, int]]:
    """For every row (the expert and SELECTED left out), at how many (task, level) pairs of
    ``block`` it is at the top, its mean within its own SEM of the best row's, of the pairs
    where it has cells: ``{row: (pairs at the top, pairs with cells)}``, most at the top first."""
    rows = [m for m in REPORTED if m not in (EXPERT, SELECTED)]
    counts = dict.fromkeys(rows, (0, 0))
    for task in tasks:
        for level in BLOCKS[block]:
            entries = {
                m: e
                for m in rows
                if (e := table.get(Key(task, m, "standard", None, block, level))) is not None
            }
            if len(entries) < 2:
                continue
            best = max(e.mean_return for e in entries.values())
            for m, e in entries.items():
                top, seen = counts[m]
                counts[m] = (top + (e.mean_return >= best - e.sem), seen + 1)
    kept = {m: c for m, c in counts.items() if c[1]}
    return dict(sorted(kept.items(), key=lambda item: -item[1][0]))


def top_overview(table: dict[Key, Entry], tasks: list[str], block: str = "sensor") -> list[str]:
    """:func:`top_counts` as report lines, one per row."""
    counts = top_counts(table, tasks, block)
    pairs = len(tasks) * len(BLOCKS[block])
    return [
        f"- {m}: at the top at {top} of its {seen} pairs"
        + (f" (it has cells at {seen} of the {pairs})" if seen < pairs else "")
        for m, (top, seen) in counts.items()
    ]


PAIRED = ("DeCIL-adaptive", "DeCIL")
"""The pair the report compares seed by seed: the adaptive filter and the one-step policy run
on the same trained networks (one training, :func:`training_key`) and the same episodes."""
CHALLENGERS = ("RecurrentBC", "NoisyBC-range", "DeCIL-unrolled")
"""The round-3 rows the report compares seed by seed with DeCIL-adaptive, on every block of
:data:`GOAL_BLOCKS` (the same episodes, their own trainings)."""


def paired_differences(
    cells: list[dict[str, Any]], task: str, method: str, baseline: str, block: str = "sensor"
) -> dict[float, tuple[float, float, int]]:
    """Level of ``block`` -> (mean over seeds of ``method``'s return minus ``baseline``'s on the
    same seed, its SEM, number of seeds) for ``task``: the SEM over seeds of the per-seed
    differences with two seeds or more, else ``method``'s episode SEM. Levels without a pair
    are left out."""
    by_seed: dict[int, dict[str, dict[float, dict[str, Any]]]] = {}
    for cell in cells:
        c = cell["cell"]
        if c["task"] == task and c["method"] in (method, baseline) and block in cell["evaluations"]:
            rows = {row["level"]: row for row in cell["evaluations"][block]}
            by_seed.setdefault(c["seed"], {})[c["method"]] = rows
    pairs = [runs for runs in by_seed.values() if len(runs) == 2]
    differences = {}
    for level in BLOCKS[block]:
        present = [runs for runs in pairs if level in runs[method] and level in runs[baseline]]
        if not present:
            continue
        gaps = [
            r[method][level]["mean_return"] - r[baseline][level]["mean_return"] for r in present
        ]
        if len(gaps) > 1:
            sem = float(np.std(gaps, ddof=1) / np.sqrt(len(gaps)))
        else:
            sem = float(present[0][method][level]["sem_return"])
        differences[level] = (float(np.mean(gaps)), sem, len(gaps))
    return differences


def paired_table(
    cells: list[dict[str, Any]],
    tasks: list[str],
    pair: tuple[str, str] = PAIRED,
    block: str = "sensor",
) -> list[str]:
    """Markdown table of :func:`paired_differences` for ``pair`` (method, baseline) on
    ``block``: a row per task, a column per level, "difference ± SEM (difference / SEM)"."""
    method, baseline = pair
    lines = md_head("task (seeds)", *(f"k = {level:g}" for level in BLOCKS[block]))
    for task in tasks:
        differences = paired_differences(cells, task, method, baseline, block)
        if not differences:
            continue
        n_seeds = max(n for _, _, n in differences.values())
        entries = []
        for level in BLOCKS[block]:
            if level not in differences:
                entries.append("–")
                continue
            gap, sem, _ = differences[level]
            entries.append(f"{gap:+.2f} ± {sem:.2f} ({gap / max(sem, 1e-9):+.1f})")
        lines.append(md_row(f"{task} ({n_seeds})", *entries))
    return lines


def seeds_label(cells: list[dict[str, Any]], task: str) -> str:
    """How many seeds ``task``'s methods have: "3 seeds", or "1-2 seeds per method" while some
    methods have fewer stored seeds than others (their rows then average different seeds)."""
    per_method: dict[str, set[int]] = {}
    for cell in (c["cell"] for c in cells if c["cell"]["task"] == task):
        per_method.setdefault(cell["method"], set()).add(cell["seed"])
    counts = sorted({len(seeds) for seeds in per_method.values()})
    if len(counts) == 1:
        return f"{counts[0]} seed" + ("s" if counts[0] > 1 else "")
    return f"{counts[0]}-{counts[-1]} seeds per method"


def level_summary(
    table: dict[Key, Entry],
    tasks: list[str],
    seeds: dict[str, str],
    level: float,
    block: str = "sensor",
) -> list[str]:
    """Markdown table of ``block`` at ``level``: a row per method, a column per task (headed
    with ``seeds[task]``, its :func:`seeds_label`); "–" where a cell is missing."""
    methods = [m for m in REPORTED if any(k.method == m for k in table)]
    lines = md_head("method", *(f"{task} ({seeds[task]})" for task in tasks))
    for method in methods:
        entries = [
            _fmt(
                table.get(Key(task, method, "standard", None, block, level)),
                task != INTERSECTION,
            )
            for task in tasks
        ]
        lines.append(md_row(method, *entries))
    return lines


def selected_cells(
    cells: list[dict[str, Any]], chosen: dict[tuple[str, int], str]
) -> list[dict[str, Any]]:
    """The :data:`SELECTED` row's cells: for each ``(task, seed): method`` of ``chosen`` whose
    cell is stored, a copy of that cell under the name SELECTED, with ``selected_from``."""
    stored = {(c["cell"]["task"], c["cell"]["method"], c["cell"]["seed"]): c for c in cells}
    return [
        {
            **stored[task, method, seed],
            "cell": {**stored[task, method, seed]["cell"], "method": SELECTED},
            "selected_from": method,
        }
        for (task, seed), method in sorted(chosen.items())
        if (task, method, seed) in stored
    ]


def clean_agreement(iid: list[dict[str, Any]], noniid: list[dict[str, Any]]) -> str:
    """A sentence on how many (task, method, seed) have the same clean return in their
    ``noniid`` cell as in their ``iid`` cell (their trainings then gave the same weights: a
    ``noniid`` cell retrains unless the same commit's weights are stored)."""

    def key(cell: dict[str, Any]) -> tuple[str, str, int]:
        return cell["cell"]["task"], cell["cell"]["method"], cell["cell"]["seed"]

    def clean_return(cell: dict[str, Any]) -> float:  # every block starts with level 0
        return next(iter(cell["evaluations"].values()))[0]["mean_return"]

    clean = {key(cell): clean_return(cell) for cell in iid}
    pairs = [(clean[key(cell)], clean_return(cell)) for cell in noniid if key(cell) in clean]
    same = sum(a == b for a, b in pairs)
    return (
        f"The clean return of a `noniid` cell equals its `iid` cell's at {same} of {len(pairs)} "
        "(task, method, seed) with both (equal: the same trained weights)."
    )


def write_report(out: Path) -> Path:
    """robustness.md (the goal overviews, then a table per task and block with its goal
    checks), robustness.csv and robustness.png beside ``out`` from the cells in ``out/cells``
    and ``out/cells/noniid`` (and the :data:`SELECTED` row from the choices stored in
    ``out/../context_noise_selection/cells``); returns the markdown's path."""
    iid = load_cells(out / "cells")
    noniid = load_cells(out / "cells" / "noniid")
    selections = load_cells(out.parent / "context_noise_selection" / "cells")
    chosen = {(c["cell"]["task"], c["cell"]["seed"]): c["chosen"] for c in selections}
    unknown = {key: method for key, method in chosen.items() if method not in SELECTION_CHOICES}
    if unknown:
        raise ValueError(f"selection cells chose rows outside {SELECTION_CHOICES}: {unknown}")
    cells = [*iid, *selected_cells(iid, chosen), *noniid, *selected_cells(noniid, chosen)]
    table = aggregate(cells)
    tasks = [t for t in TASKS if any(c["cell"]["task"] == t for c in cells)]
    study_tasks = [t for t in tasks if t not in FRESH_TASKS]
    fresh = [t for t in tasks if t in FRESH_TASKS]
    lines = [
        "# Robustness to sensor and actuator noise",
        "",
        "Generated by `python -m benchmarks.robustness report` from the cells under",
        "`benchmarks/results/robustness/cells/` (`... run` makes them; each records its command,",
        "commit and versions). Return: mean over seeds ± its SEM (episode SEM with one seed);",
        "MetaWorld cells add the success rate in brackets, at the final step / at any step (on",
        "door-open the expert opens the door but does not hold it open at step 500: its final-step",
        "rate is 0 at a clean return of 4450). Sensor / actuator levels are multiples of each dim's",
        "demo std; mix levels are the paper's mixing fractions. Row DeCIL-adaptive-select is no",
        "new training: per seed, the DeCIL-adaptive or DeCIL-adaptive-ctx0.2 cell whose context",
        "noise the held-out demos chose (`benchmarks/results/context_noise_selection.md`). Its",
        "rule was designed after seeing both rows on Intersection and on seed 1 of",
        "button-press-topdown and coffee-pull (`benchmarks/results/robustness_notes.md`).",
        "",
        "Round 3 adds the rows NoisyBC-range, RecurrentBC and DeCIL-unrolled, the blocks sensor-ou (an",
        "Ornstein-Uhlenbeck drift of time constant 10 steps and stationary std k x each dim's",
        "demo std) and sensor-outliers (each dim of a reading off by +-6 k x its demo std with",
        "probability 3%), stored as cells of their own under `cells/noniid/`, and the tasks",
        f"{' and '.join(FRESH_TASKS)}, chosen before their first cell ran",
        "(`robustness_notes.md`), whose goal is judged apart. " + clean_agreement(iid, noniid),
        "",
        "Each DeCIL configuration on its own, with the same settings on every task: clean",
        "return within 2% of BC's; at each noisy level at least the best other method within",
        "1 SEM (RecurrentBC and NoisyBC-range included), and more than 2 SEM above BC where BC",
        "lost a quarter of its clean return (the per-task sections below give each verdict).",
        "",
    ]
    for block in GOAL_BLOCKS:
        for label, group in (("every study task", study_tasks), ("the fresh tasks", fresh)):
            overview = goal_overview(table, group, block)
            if overview:
                lines += [f"## The goal ({block} block, {label})", "", *overview, ""]
    lines += [
        "## Which rows are at the top (sensor block)",
        "",
        "Every row, DeCIL's and the baselines' alike, at each (task, level) pair of the sensor",
        "block (clean included): at the top when its mean return is within its own SEM of the",
        "best row's. Counted over the pairs where the row has cells.",
        "",
    ]
    for label, group in (("Every study task", study_tasks), ("The fresh tasks", fresh)):
        if group:
            lines += [f"{label}:", "", *top_overview(table, group), ""]
    seeds = {task: seeds_label(cells, task) for task in tasks}
    for block in GOAL_BLOCKS:
        if not any(key.mode == block for key in table):
            continue
        for level in SUMMARY_LEVELS:
            lines += [
                f"## {block.capitalize()} noise at k = {level:g}, every task",
                "",
                *level_summary(table, tasks, seeds, level, block),
                "",
            ]
    lines += [
        f"## {PAIRED[0]} minus {PAIRED[1]}, seed by seed (sensor block)",
        "",
        "The same trained networks and the same episodes, run as the adaptive filter and as the",
        "one-step policy: the mean over seeds of the per-seed return difference ± its SEM over",
        "seeds (with one seed: the adaptive row's episode SEM), and the difference in SEMs.",
        "",
        *paired_table(cells, tasks),
        "",
    ]
    for challenger in CHALLENGERS:
        lines += [
            f"## {challenger} minus {PAIRED[0]}, seed by seed",
            "",
            "The same episodes, each row's own training; as above (with one seed: the "
            f"{challenger} row's episode SEM).",
            "",
        ]
        tables = {
            block: paired_table(cells, tasks, (challenger, PAIRED[0]), block)
            for block in GOAL_BLOCKS
        }
        for block, table_lines in tables.items():
            if len(table_lines) > 2:
                lines += [f"### {block}", "", *table_lines, ""]
        if all(len(table_lines) <= 2 for table_lines in tables.values()):
            lines += ["No pair of cells stored yet.", ""]
    for task in tasks:
        methods = [m for m in REPORTED if any(k.task == task and k.method == m for k in table)]
        lines += [f"## {task} ({seeds[task]})", ""]
        for block, levels in BLOCKS.items():
            if not any(key.task == task and key.mode == block for key in table):
                continue
            lines += [f"### {block}", "", *md_head("method", *(f"{x:g}" for x in levels))]
            for method in methods:
                series = Series(task, method, "standard", None, block)
                lines.append(
                    md_row(
                        method,
                        *(_fmt(table.get(series.at(x)), task != INTERSECTION) for x in levels),
                    )
                )
            lines.append("")
        for block in GOAL_BLOCKS:
            check = goal_check(table, task, methods, block)
            if check:
                lines += [f"### Goal check ({block} block)", "", *check, ""]
    out.mkdir(parents=True, exist_ok=True)
    (out.parent / "robustness.md").write_text("\n".join(lines))
    (out.parent / "robustness.csv").write_text("\n".join(csv_lines(table)) + "\n")
    _plot(table, tasks, out.parent / "robustness.png")
    return out.parent / "robustness.md"


PLOTTED = (
    ("sensor", "return"),
    ("sensor", "success"),
    ("actuator", "return"),
    ("actuator", "success"),
    ("sensor-ou", "return"),
    ("sensor-outliers", "return"),
)
"""The PNG's columns: (block, quantity); a row per task (success: the any-step rate, MetaWorld,
since door-open's final-step rate is 0 for every method, the expert included)."""


LINE_STYLES = {EXPERT: "--", SELECTED: ":"}
"""Dashed: the expert; dotted: the SELECTED row, drawn over the row it copies per seed."""
_COLORS = (*(f"C{i}" for i in range(10)), "black", "lime", "magenta", "gold", "navy")
"""A color per method in REPORTED order (matplotlib's ten, then five more)."""


def _plot(table: dict[Key, Entry], tasks: list[str], path: Path) -> None:
    """robustness.png: return and any-step success vs sensor and actuator noise, a row per task."""
    plt = pyplot()
    if plt is None:
        return
    figure, axes = plt.subplots(
        len(tasks), len(PLOTTED), figsize=(3.6 * len(PLOTTED), 2.8 * len(tasks)), squeeze=False
    )
    for row, task in zip(axes, tasks, strict=True):
        for axis, (block, quantity) in zip(row, PLOTTED, strict=True):
            if quantity == "success" and task == INTERSECTION:
                axis.axis("off")
                axis.text(0.5, 0.5, f"{task}: no success signal", ha="center", fontsize=8)
                continue
            for method in REPORTED:
                points = sorted(
                    (k.level, v) for k, v in table.items()
                    if k.task == task and k.method == method and k.mode == block
                )  # fmt: skip
                if not points:
                    continue
                levels = [level for level, _ in points]
                if quantity == "return":
                    values = [entry.mean_return for _, entry in points]
                    errors = [entry.sem for _, entry in points]
                else:
                    values, errors = [entry.success_any for _, entry in points], None
                axis.errorbar(
                    levels, values, yerr=errors, marker="o", markersize=3, capsize=2,
                    label=method, linestyle=LINE_STYLES.get(method, "-"),
                    color=_COLORS[REPORTED.index(method) % len(_COLORS)],
                )  # fmt: skip
            name = "success (any step)" if quantity == "success" else quantity
            axis.set_title(f"{task}: {name}, {block} noise", fontsize=8)
            axis.set_xlabel(f"{block} noise (x demo std)", fontsize=8)
    legend = {}  # one entry per method over every panel, in REPORTED order
    for axis in axes.flat:
        legend.update(zip(*reversed(axis.get_legend_handles_labels()), strict=True))
    names = [m for m in REPORTED if m in legend]
    figure.legend(
        [legend[m] for m in names], names, loc="lower center", ncol=len(names), fontsize=7
    )
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    figure.savefig(path, dpi=90)
    plt.close(figure)


def _job(args: argparse.Namespace) -> tuple[list[Cell], RunCell]:
    tasks = tuple(args.tasks[:1]) if args.quick else tuple(args.tasks)
    cells = plan(tasks, tuple(args.methods), 1 if args.quick else args.seeds, tuple(args.groups))
    return cells, functools.partial(run_cell, quick=args.quick, trained_dir=args.out / "trained")


def main() -> None:
    parser, run = study_parser("robustness", __doc__, DEFAULT_OUT, "3 demos, 20 epochs, 2 levels")
    run.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    run.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    run.add_argument("--groups", nargs="+", default=list(GROUPS), choices=GROUPS)
    run_study(parser, _job, write_report)


if __name__ == "__main__":
    main()
