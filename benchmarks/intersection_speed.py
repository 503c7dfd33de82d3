"""Time Intersection demonstration collection: vectorized vs per-candidate loop.

Collects N episodes (default 20) of 20 steps in which both cars are driven by the Boltzmann
demonstrator (one robot and one human decision per step), once with the vectorized
:func:`rollout_demonstrators` (all episodes in parallel) and once with the original-style
per-candidate loop (:mod:`benchmarks.reference.intersection`). Also times the vectorized sampler
used one decision at a time (B=1, as inside ``IntersectionEnv.step``) and ``Demos.collect``.

    python -m benchmarks.intersection_speed [--episodes 20] [--repeats 5]
    python -m benchmarks.intersection_speed --quick    # 4 episodes, 1 repeat (seconds)

Writes ``benchmarks/results/intersection_speed.md`` (``--quick``: only to an explicit ``--out``).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

from benchmarks.common import RESULTS, machine_line, publish
from benchmarks.reference.intersection import reference_rollout_demonstrators
from benchmarks.report import md_head, md_row
from sb3_decil import Demos, IntersectionExpert
from sb3_decil.envs import INTERSECTION_ID
from sb3_decil.envs.intersection import HUMAN_GOAL, HUMAN_MODELS, ROBOT_GOAL, boltzmann_actions

HORIZON = 20  # steps per episode


def rollout_demonstrators(
    x0: np.ndarray,
    y0: np.ndarray,
    rng: np.random.Generator,
    horizon: int = 20,
    human: str = "boltzmann",
    beta: float = 20.0,
    n_candidates: int = 100,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll out B episodes in parallel with both cars driven by the demonstrator (the
    vectorized ``boltzmann_actions`` of :mod:`sb3_decil.envs.intersection`).

    :param x0: robot start positions, shape ``(B, 2)``.
    :param y0: human start positions, shape ``(B, 2)``.
    :param rng: generator for all demonstrator decisions.
    :return: ``(states, robot_actions, human_actions)`` with shapes ``(B, horizon + 1, 4)``,
        ``(B, horizon, 2)``, ``(B, horizon, 2)`` (float64); ``states[:, t] = [x_t, y_t]``.
    """
    if human not in HUMAN_MODELS:
        raise ValueError(f"human must be one of {HUMAN_MODELS}, got {human!r}")
    x = np.array(x0, dtype=np.float64, ndmin=2)
    y = np.array(y0, dtype=np.float64, ndmin=2)
    n = x.shape[0]
    states = np.empty((n, horizon + 1, 4))
    robot = np.empty((n, horizon, 2))
    hum = np.empty((n, horizon, 2))
    for t in range(horizon):
        states[:, t, :2], states[:, t, 2:] = x, y
        robot[:, t] = boltzmann_actions(x, y, ROBOT_GOAL, rng, beta=beta, n_candidates=n_candidates)
        other = None if human == "self_centered" else x
        hum[:, t] = boltzmann_actions(
            y, other, HUMAN_GOAL, rng, beta=beta, n_candidates=n_candidates
        )
        x = x + robot[:, t]
        y = y + hum[:, t]
    states[:, horizon, :2], states[:, horizon, 2:] = x, y
    return states, robot, hum


def _starts(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot and human start positions, each ``(n, 2)``, in the default start region."""
    rng = np.random.default_rng(seed)
    x0 = np.c_[rng.uniform(-10, 0, n), rng.uniform(-10, 10, n)]
    y0 = np.c_[rng.uniform(-10, 10, n), rng.uniform(-10, 0, n)]
    return x0, y0


def _best_time(fn: Callable[[], object], repeats: int) -> float:
    """Fastest of ``repeats`` calls of ``fn``, in seconds."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _sequential_vectorized(x0: np.ndarray, y0: np.ndarray, seed: int) -> None:
    """Vectorized sampler, but one episode / one decision at a time (B=1)."""
    rng = np.random.default_rng(seed)
    for i in range(x0.shape[0]):
        rollout_demonstrators(x0[i : i + 1], y0[i : i + 1], rng)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None, help="default: results/, not --quick")
    parser.add_argument("--quick", action="store_true", help="4 episodes, 1 repeat")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.repeats = 4, 1
    elif args.out is None:
        args.out = RESULTS / "intersection_speed.md"

    x0, y0 = _starts(args.episodes, seed=0)
    rollout_demonstrators(x0, y0, np.random.default_rng(1))  # warm-up
    t_vec = _best_time(
        lambda: rollout_demonstrators(x0, y0, np.random.default_rng(1)), args.repeats
    )
    t_seq = _best_time(lambda: _sequential_vectorized(x0, y0, 1), args.repeats)
    ref_repeats = max(1, args.repeats // 2)
    t_ref = _best_time(
        lambda: reference_rollout_demonstrators(x0, y0, np.random.default_rng(1)), ref_repeats
    )
    env = gym.make(INTERSECTION_ID)
    Demos.collect(env, IntersectionExpert(), n_episodes=2, seed=0)  # warm-up
    t_collect = _best_time(
        lambda: Demos.collect(env, IntersectionExpert(), n_episodes=args.episodes, seed=0),
        args.repeats,
    )
    decisions = args.episodes * HORIZON * 2

    def row(label: str, seconds: float, speedup: str) -> str:
        return md_row(label, f"{seconds:.4f}", f"{1e6 * seconds / decisions:.1f}", speedup)

    lines = [
        "# Intersection demonstrator speed",
        "",
        f"Collecting {args.episodes} episodes x {HORIZON} steps x 2 cars = {decisions} Boltzmann "
        f"decisions (100 candidates each); best of {args.repeats} runs (reference: best of "
        f"{ref_repeats}).",
        "",
        *md_head("implementation", "time [s]", "per decision [us]", "speed-up vs reference"),
        row("reference per-candidate loop", t_ref, "1.0x"),
        row("vectorized, one decision at a time (B=1)", t_seq, f"{t_ref / t_seq:.1f}x"),
        row(
            "`Demos.collect(gym.make(...), IntersectionExpert())` (the public API; env overhead "
            "included)",
            t_collect,
            f"**{t_ref / t_collect:.1f}x**",
        ),
        row(
            f"vectorized, all episodes in parallel (B={args.episodes})",
            t_vec,
            f"**{t_ref / t_vec:.1f}x**",
        ),
        "",
        machine_line(),
        "",
    ]
    publish("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
