"""Noise study on highway-env's intersection (``sb3_decil/HighwayIntersection-v0``).

The robustness study's sensor and actuator blocks (:mod:`benchmarks.robustness`) on a driving
simulator: each cell trains one method on 10 successful expert demos of one seed and evaluates
its final weights under i.i.d. Gaussian noise of ``k`` x each dim's demo std on the
observations (``sensor``) or on the actions (``actuator``), the expert under the same noise as
the reference row. Every level runs 20 episodes (seeded, the same scenes for every method and
level); the clean level 0 is evaluated once and reported in both blocks. Besides the return,
each level records the success rate (arrived at the left-turn exit without a crash) and the
crash rate.

    python -m benchmarks.highway_intersection run [--methods ...] [--seeds 3] [--workers 1]
    python -m benchmarks.highway_intersection run --quick --out /tmp/highway   # smoke (~1 min)
    python -m benchmarks.highway_intersection report
    python -m benchmarks.highway_intersection measure [--episodes 200]   # steps/s, expert rates

Size: 7 methods x 3 seeds = 21 cells of 7 evaluations x 20 episodes (~85 steps each) plus
training: ~8 min of CPU per cell (the expert's: 0.4 episodes/s), ~3 h for the study on one
free core with one worker; ~12 min per cell and ~4-5 h on a 2-core machine shared with two
other jobs.
Results: ``benchmarks/results/highway_intersection.md`` + CSV + PNG.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.common import (
    DATA_DIR,
    RESULTS,
    Cell,
    Variant,
    add_allow_dirty,
    check_run_target,
    dirty_allowed,
    legacy_lines,
    load_cells,
    machine_line,
    publish,
    run_cells,
)
from benchmarks.report import (
    Entry,
    Key,
    Series,
    aggregate,
    csv_lines,
    md_head,
    md_row,
    notes_lines,
    pyplot,
    rows_by_key,
)
from sb3_decil import BC, DeCIL, DiffusionPolicy, NoisyBC, StableBC, collect_demos
from sb3_decil.data.demos import Demos
from sb3_decil.envs import HIGHWAY_INTERSECTION_ID
from sb3_decil.evaluation import evaluate_under_noise

DEFAULT_OUT = RESULTS / "highway_intersection"
TASK = "highway-intersection"
SENSOR_LEVELS = (0.0, 0.05, 0.1, 0.25)
ACTUATOR_LEVELS = (0.5, 1.0, 2.0)
"""Noise levels (multiples of each dim's demo std); level 0 is shared by both blocks. Sensor
levels are small because positions vary over the whole route in the demos (std ~30 m): 0.1 x
std is ~3 m of position noise."""
N_DEMOS = 10
N_EPISODES = 20
N_ENVS = 10
EGO_DIMS = (1, 2, 3, 4, 5, 6)
"""The ego's x, y, vx, vy, cos_h, sin_h in the observation: the state the actions drive."""

VARIANTS = {
    variant.name: variant
    for variant in (
        Variant("BC", BC),
        Variant("NoisyBC", NoisyBC),
        Variant("DiffusionPolicy", DiffusionPolicy),
        Variant("DeCIL", DeCIL),
        Variant("DeCIL-filter", DeCIL, {"inference": "filter", "context_noise_std": 0.2}),
        Variant(
            "StableBC",
            StableBC,
            {"dynamics": "learned", "controlled_dims": EGO_DIMS, "penalty_rows": 128},
        ),
    )
}
"""Trained methods with their defaults; DeCIL-filter as in the robustness study; StableBC with
a learned model, penalized on the ego's block of the closed-loop Jacobian."""
EXPERT = "Expert"
METHODS = (EXPERT, *VARIANTS)
QUICK_METHODS = (EXPERT, "BC", "DeCIL")


class OutcomeRecorder(gym.Wrapper):
    """Records ``info["crashed"]`` at the end of each episode; a reset with a seed (the start
    of an evaluation) opens a new list in :attr:`evaluations`."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.evaluations: list[list[bool]] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None or not self.evaluations:
            self.evaluations.append([])
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any):
        observation, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self.evaluations[-1].append(bool(info["crashed"]))
        return observation, reward, terminated, truncated, info


def crash_rates(recorders: list[OutcomeRecorder], n_episodes: int) -> list[float]:
    """Crash rate of each evaluation, counting sub-env ``i``'s first ``(n_episodes + i) //
    n_envs`` episodes, the ones ``evaluate_under_noise`` counts (``run_episodes``)."""
    n_envs = len(recorders)
    rates = []
    for evaluation in range(len(recorders[0].evaluations)):
        crashed = [
            flag
            for i, recorder in enumerate(recorders)
            for flag in recorder.evaluations[evaluation][: (n_episodes + i) // n_envs]
        ]
        rates.append(float(np.mean(crashed)))
    return rates


def evaluate_block(
    policy: Any,
    levels: tuple[float, ...],
    obs_std: np.ndarray,
    act_std: np.ndarray,
    n_episodes: int,
    seed: int,
) -> list[dict[str, Any]]:
    """``evaluate_under_noise`` rows (as dicts, with ``crash_rate`` added) of ``policy`` under
    Gaussian noise of ``level`` x ``obs_std`` on observations and ``level`` x ``act_std`` on
    actions, for each level."""
    recorders: list[OutcomeRecorder] = []

    def make_env(_seed: int) -> gym.Env:
        recorders.append(OutcomeRecorder(gym.make(HIGHWAY_INTERSECTION_ID)))
        return recorders[-1]

    rows = evaluate_under_noise(
        policy,
        make_env,
        levels,
        n_episodes=n_episodes,
        seed=seed,
        n_envs=min(N_ENVS, n_episodes),
        obs_mode="gaussian",
        act_mode="gaussian",
        obs_std=obs_std,
        act_std=act_std,
    )
    return [
        {**row.__dict__, "crash_rate": rate}
        for row, rate in zip(rows, crash_rates(recorders, n_episodes), strict=True)
    ]


def demos_of_seed(seed: int, n_demos: int, data_dir: Path) -> Demos:
    """``n_demos`` successful expert episodes of ``seed`` (cached under ``data_dir``)."""
    from sb3_decil.envs.highway import HighwayIntersectionExpert

    return collect_demos(
        lambda _seed: gym.make(HIGHWAY_INTERSECTION_ID),
        HighwayIntersectionExpert(),
        n_demos,
        seed=1_000 + seed,
        only_successful=True,
        cache_path=data_dir / "highway" / f"intersection_n{n_demos}_seed{seed}.npz",
    )


def run_cell(cell: Cell, quick: bool = False, data_dir: Path = DATA_DIR) -> dict[str, Any]:
    """Train ``cell.method`` on the seed's demos (none for the expert), evaluate both blocks."""
    from sb3_decil.envs.highway import HighwayIntersectionExpert

    demos = demos_of_seed(cell.seed, 2 if quick else N_DEMOS, data_dir)
    train_seconds = 0.0
    if cell.method == EXPERT:
        policy: Any = HighwayIntersectionExpert()
    else:
        env = gym.make(HIGHWAY_INTERSECTION_ID)
        policy = VARIANTS[cell.method].build(
            cell, env.observation_space, env.action_space, seed=cell.seed
        )
        env.close()
        start = time.perf_counter()
        policy.learn_from_demos(demos, n_epochs=20 if quick else None)
        train_seconds = time.perf_counter() - start
    obs_std, act_std = demos.states().std(axis=0), demos.actions.std(axis=0)
    n_episodes = 2 if quick else N_EPISODES
    seed = 100_000 + 1_000 * cell.seed
    sensor_levels = SENSOR_LEVELS[::3] if quick else SENSOR_LEVELS
    actuator_levels = ACTUATOR_LEVELS[1:2] if quick else ACTUATOR_LEVELS
    sensor = evaluate_block(policy, sensor_levels, obs_std, 0 * act_std, n_episodes, seed)
    actuator = evaluate_block(policy, actuator_levels, 0 * obs_std, act_std, n_episodes, seed)
    return {
        "cell": cell.__dict__,
        "train_seconds": train_seconds,
        "n_demo_transitions": len(demos),
        "evaluations": {"sensor": sensor, "actuator": [sensor[0], *actuator]},
    }


def plan(methods: tuple[str, ...], seeds: int) -> list[Cell]:
    """Every (method, seed) cell, seed-major so that a partial run covers every method."""
    return [Cell(TASK, method, "standard", seed) for seed in range(seeds) for method in methods]


# ---------------------------------------------------------------------- report
def crash_table(cells: list[dict[str, Any]]) -> dict[Key, float]:
    """Key -> crash rate averaged over the seeds of ``cells``."""
    return {
        key: float(np.mean([row["crash_rate"] for row in rows]))
        for key, rows in rows_by_key(cells).items()
    }


def _fmt(entry: Entry | None, crash: float | None) -> str:
    if entry is None or crash is None:
        return "–"
    return f"{entry.success_final:.2f} / {crash:.2f} / {entry.mean_return:.1f} ± {entry.sem:.1f}"


def _speed_lines(cells: list[dict[str, Any]]) -> list[str]:
    lines = []
    for method in METHODS:
        rows = [
            row
            for cell in cells
            if cell["cell"]["method"] == method
            for row in cell["evaluations"]["sensor"]
        ]
        if rows:
            train = [c["train_seconds"] for c in cells if c["cell"]["method"] == method]
            lines.append(
                f"- {method}: {np.median([r['episodes_per_s'] for r in rows]):.2f} episodes/s "
                f"in evaluation (median over levels and seeds, 10 envs in one process), "
                f"training {np.mean(train):.0f} s"
            )
    return lines


def _closing_note(
    table: dict[Key, Entry], crashes: dict[Key, float], methods: list[str]
) -> list[str]:
    """The table at two noise levels (sensor k = 0.1, actuator k = 1) and the env's speed."""
    columns = {"clean": ("sensor", 0.0), "sensor k = 0.1": ("sensor", 0.1)}
    columns["actuator k = 1"] = ("actuator", 1.0)
    lines = ["## Closing note", "", *md_head("method", *columns)]
    for method in methods:
        keys = [
            Key(TASK, method, "standard", None, mode, level) for mode, level in columns.values()
        ]
        lines.append(md_row(method, *(_fmt(table.get(k), crashes.get(k)) for k in keys)))
    speed = RESULTS / "highway_intersection_speed.md"
    if speed.exists():
        rows = [line for line in speed.read_text().splitlines() if line.startswith("| ")][1:]
        lines += ["", "Steps/s (`highway_intersection_speed.md`):", "", *md_head("what", "steps/s")]
        lines += [row for row in rows if not row.startswith("|---")]
        notes = [
            line for line in speed.read_text().splitlines() if line.startswith(("BC ", "Expert "))
        ]
        lines += ["", *notes]
    return [*lines, ""]


def _csv(table: dict[Key, Entry], crashes: dict[Key, float]) -> list[str]:
    """:func:`benchmarks.report.csv_lines` with a ``crash_rate`` column."""
    by_fields = {tuple(str(x) for x in key): crash for key, crash in crashes.items()}
    header, *rows = csv_lines(table)
    n_key = len(Key._fields)
    return [
        f"{header},crash_rate",
        *(f"{row},{by_fields[tuple(row.split(',')[:n_key])]:.6g}" for row in rows),
    ]


NOTES = "highway_intersection_notes.md"


def write_report(out: Path) -> None:
    """highway_intersection.md/.csv/.png beside ``out`` from the cells in ``out/cells``, with
    the findings of ``NOTES`` (beside ``out``) when present."""
    cells = load_cells(out / "cells")
    table, crashes = aggregate(cells), crash_table(cells)
    seeds = sorted({c["cell"]["seed"] for c in cells})
    methods = [m for m in METHODS if any(k.method == m for k in table)]
    blocks = {"sensor": SENSOR_LEVELS, "actuator": (0.0, *ACTUATOR_LEVELS)}
    lines = [
        "# Noise study on highway-env's intersection (`sb3_decil/HighwayIntersection-v0`)",
        "",
        "Generated by `python -m benchmarks.highway_intersection report` from the cells under",
        "`benchmarks/results/highway_intersection/cells/` (`... run` makes them; each records its",
        "command, commit and versions). Each entry: success rate / crash rate / return (mean over",
        "seeds ± its SEM; episode SEM with one seed), over 20 seeded episodes per seed and level.",
        "Levels are multiples of each dim's demo std (10 successful expert demos per seed).",
        f"Cells: {len(cells)} of {len(METHODS) * len(seeds)} ({len(METHODS)} methods x seeds "
        f"{seeds}).",
        "",
    ]
    lines += legacy_lines(cells)
    lines += notes_lines(out.parent / NOTES)
    for block, levels in blocks.items():
        lines += [f"## {block}", "", *md_head("method", *(f"k = {x:g}" for x in levels))]
        for method in methods:
            series = Series(TASK, method, "standard", None, block)
            lines.append(
                md_row(
                    method,
                    *(_fmt(table.get(series.at(x)), crashes.get(series.at(x))) for x in levels),
                )
            )
        lines.append("")
    lines += ["## Speed", "", *_speed_lines(cells), ""]
    lines += _closing_note(table, crashes, methods)
    out.mkdir(parents=True, exist_ok=True)
    (out.parent / "highway_intersection.md").write_text("\n".join(lines))
    (out.parent / "highway_intersection.csv").write_text("\n".join(_csv(table, crashes)) + "\n")
    _plot(table, crashes, out.parent / "highway_intersection.png")


def _plot(table: dict[Key, Entry], crashes: dict[Key, float], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    figure, axes = plt.subplots(2, 2, figsize=(9, 6), squeeze=False)
    for column, block in enumerate(("sensor", "actuator")):
        for method in METHODS:
            keys = sorted(
                (k for k in table if k.method == method and k.mode == block), key=lambda k: k.level
            )
            if not keys:
                continue
            style = "--" if method == EXPERT else "-"
            levels = [k.level for k in keys]
            axes[0][column].plot(
                levels, [table[k].success_final for k in keys], style, marker="o", label=method
            )
            axes[1][column].plot(levels, [crashes[k] for k in keys], style, marker="o")
        axes[0][column].set_title(f"{block} noise", fontsize=9)
        axes[1][column].set_xlabel("noise (x demo std)")
    axes[0][0].set_ylabel("success rate")
    axes[1][0].set_ylabel("crash rate")
    axes[0][1].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _steps_per_second(env: gym.Env, act: Any, n_steps: int) -> float:
    """Steps/s of ``env`` driven by ``act(observation)`` for ``n_steps`` (resets included)."""
    observation, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(n_steps):
        observation, _, terminated, truncated, _ = env.step(act(observation))
        if terminated or truncated:
            observation, _ = env.reset()
    return n_steps / (time.perf_counter() - start)


def measure(n_episodes: int, out: Path) -> None:
    """Steps/s of highway-env's own intersection, of this env, of its expert and of a BC
    evaluation, and the expert's success and crash rates over ``n_episodes`` seeded episodes;
    written to ``<out>/highway_intersection_speed.md``."""
    from benchmarks.common import single_thread
    from sb3_decil.envs.highway import DEFAULT_CONFIG, HighwayIntersectionExpert
    from sb3_decil.evaluation import make_vec_env, run_episodes

    single_thread()
    hold = lambda observation: np.array([0.2, 0.0])  # noqa: E731  (a constant action)
    same_settings = {
        "action": {"type": "ContinuousAction"},
        **{k: DEFAULT_CONFIG[k] for k in ("policy_frequency", "simulation_frequency")},
        "spawn_probability": DEFAULT_CONFIG["spawn_probability"],
        "observation": {"type": "Kinematics", "vehicles_count": DEFAULT_CONFIG["vehicles_count"]},
    }
    speeds = {
        "highway-env intersection-v0, its defaults (1 action/s, discrete)": _steps_per_second(
            gym.make("intersection-v0"), lambda observation: 1, 40
        ),
        "highway-env intersection-v0, this env's settings": _steps_per_second(
            gym.make("intersection-v0", config=same_settings), hold, 200
        ),
        "HighwayIntersection-v0, constant action": _steps_per_second(
            gym.make(HIGHWAY_INTERSECTION_ID), hold, 400
        ),
    }
    env, expert = gym.make(HIGHWAY_INTERSECTION_ID), HighwayIntersectionExpert()
    outcomes, steps = [], 0
    start = time.perf_counter()
    for seed in range(n_episodes):
        observation, _ = env.reset(seed=seed)
        done = False
        while not done:
            observation, _, terminated, truncated, info = env.step(expert(observation))
            done, steps = terminated or truncated, steps + 1
        outcomes.append((info["success"], info["crashed"], truncated))
    speeds["HighwayIntersection-v0 driven by its expert"] = steps / (time.perf_counter() - start)
    success, crashed, timed_out = np.mean(outcomes, axis=0)
    demos = demos_of_seed(0, N_DEMOS, DATA_DIR)
    policy = BC(env.observation_space, env.action_space, seed=0)
    policy.learn_from_demos(demos, n_epochs=50)
    venv = make_vec_env(lambda: gym.make(HIGHWAY_INTERSECTION_ID), N_ENVS)
    venv.seed(0)
    start = time.perf_counter()
    lengths = run_episodes(policy, venv, N_EPISODES)["lengths"]
    elapsed = time.perf_counter() - start
    speeds[f"evaluation of a BC policy ({N_ENVS} envs in one DummyVecEnv)"] = (
        lengths.sum() / elapsed
    )
    lines = [
        "# HighwayIntersection-v0: speed and expert rates",
        "",
        "Generated by `python -m benchmarks.highway_intersection measure`, one torch thread, on a",
        "machine that may be shared with other jobs (absolute numbers vary with the load; the",
        "ratios are the point).",
        "",
        *md_head("what", "steps/s"),
        *(md_row(name, f"{value:.1f}") for name, value in speeds.items()),
        "",
        f"BC evaluation: {N_EPISODES / elapsed:.2f} episodes/s, {lengths.mean():.0f} steps/episode.",
        "",
        f"Expert over {n_episodes} episodes (seeds 0-{n_episodes - 1}, {steps / n_episodes:.0f}"
        f" steps/episode): success {success:.3f}, crash {crashed:.3f}, time-out {timed_out:.3f}.",
        "",
        machine_line(),
        "",
    ]
    publish("\n".join(lines), out / "highway_intersection_speed.md")


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.highway_intersection", description=__doc__
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("--methods", nargs="+", default=None, choices=METHODS)
    run.add_argument("--seeds", type=int, default=3)
    run.add_argument("--workers", type=int, default=1)
    run.add_argument(
        "--quick", action="store_true", help="1 seed, Expert/BC/DeCIL, 2 demos, 20 epochs"
    )
    add_allow_dirty(run)
    run.add_argument("--out", type=Path, default=DEFAULT_OUT)
    report = sub.add_parser("report")
    report.add_argument("--out", type=Path, default=DEFAULT_OUT)
    speed = sub.add_parser("measure", help="steps/s and the expert's success and crash rates")
    speed.add_argument("--episodes", type=int, default=200)
    speed.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.command == "measure":
        measure(args.episodes, args.out)
        return
    if args.command == "run":
        if args.seeds < 1 or args.workers < 1:
            parser.error("--seeds and --workers must be >= 1")
        methods = args.methods or (QUICK_METHODS if args.quick else METHODS)
        cells = plan(tuple(methods), 1 if args.quick else args.seeds)
        check_run_target(
            parser, args.out, DEFAULT_OUT, args.quick, args.out / "cells", dirty_allowed(args)
        )
        data_dir = args.out / "demos" if args.quick else DATA_DIR
        run_cells(
            cells,
            functools.partial(run_cell, quick=args.quick, data_dir=data_dir),
            args.out / "cells",
            args.workers,
            allow_dirty=dirty_allowed(args),
        )
    write_report(args.out)
    print(f"wrote {args.out.parent / 'highway_intersection.md'}")


if __name__ == "__main__":
    main()
