"""Time Intersection demonstration collection: vectorized vs per-candidate loop.

Collects N episodes (default 20) of 20 steps in which both cars are driven by the
Boltzmann demonstrator (one robot and one human decision per step), once with the
vectorized :func:`rollout_demonstrators` (all episodes in parallel) and once with
the original-style per-candidate Python loop. Also times the vectorized sampler
used one decision at a time (B=1, as inside ``IntersectionEnv.step``).

Usage: ``python benchmarks/intersection_speed.py [--episodes 20] [--repeats 5]``
Writes ``benchmarks/results/intersection_speed.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

try:
    from sb3_decil.envs import intersection
except ImportError:  # running from a source checkout without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from sb3_decil.envs import intersection

import gymnasium as gym  # noqa: E402

import sb3_decil  # noqa: E402,F401  (registers the env)
from sb3_decil import Demos  # noqa: E402
from sb3_decil.experts import IntersectionExpert  # noqa: E402

rollout_demonstrators = intersection.rollout_demonstrators
reference_rollout_demonstrators = intersection.reference_rollout_demonstrators


def _starts(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x0 = np.c_[rng.uniform(-10, 0, n), rng.uniform(-10, 10, n)]
    y0 = np.c_[rng.uniform(-10, 10, n), rng.uniform(-10, 0, n)]
    return x0, y0


def _best_time(fn, repeats: int) -> float:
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
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).resolve().parent / "results" / "intersection_speed.md",
    )
    args = parser.parse_args()

    x0, y0 = _starts(args.episodes, seed=0)
    rollout_demonstrators(x0, y0, np.random.default_rng(1))  # warm-up
    t_vec = _best_time(
        lambda: rollout_demonstrators(x0, y0, np.random.default_rng(1)), args.repeats
    )
    t_seq = _best_time(lambda: _sequential_vectorized(x0, y0, 1), args.repeats)
    t_ref = _best_time(
        lambda: reference_rollout_demonstrators(x0, y0, np.random.default_rng(1)),
        max(1, args.repeats // 2),
    )
    env = gym.make("sb3_decil/Intersection-v0")
    Demos.collect(env, IntersectionExpert(), n_episodes=2, seed=0)  # warm-up
    t_collect = _best_time(
        lambda: Demos.collect(env, IntersectionExpert(), n_episodes=args.episodes, seed=0),
        args.repeats,
    )
    decisions = args.episodes * 20 * 2
    ratio = t_ref / t_vec
    ratio_seq = t_ref / t_seq

    lines = [
        "# Intersection demonstrator speed",
        "",
        f"Collecting {args.episodes} episodes x 20 steps x 2 cars = {decisions} Boltzmann "
        "decisions (100 candidates each); best of "
        f"{args.repeats} runs (reference: best of {max(1, args.repeats // 2)}).",
        "",
        "| implementation | time [s] | per decision [us] | speed-up vs reference |",
        "|---|---|---|---|",
        f"| reference per-candidate loop | {t_ref:.4f} | {1e6 * t_ref / decisions:.1f} | 1.0x |",
        f"| vectorized, one decision at a time (B=1) | {t_seq:.4f} | "
        f"{1e6 * t_seq / decisions:.1f} | {ratio_seq:.1f}x |",
        f"| `Demos.collect(gym.make(...), IntersectionExpert())` (the public API; env "
        f"overhead included) | {t_collect:.4f} | {1e6 * t_collect / decisions:.1f} | "
        f"**{t_ref / t_collect:.1f}x** |",
        f"| vectorized, all episodes in parallel (B={args.episodes}) | {t_vec:.4f} | "
        f"{1e6 * t_vec / decisions:.1f} | **{ratio:.1f}x** |",
        "",
        "Machine:",
        "",
        f"* processor: `{platform.processor() or 'unknown'}` ({platform.machine()})",
        f"* cpu count: {os.cpu_count()}",
        f"* python {platform.python_version()}, numpy {np.__version__}, {platform.platform()}",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
