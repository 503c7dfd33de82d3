"""Fig. 1 of the paper: the vector field of a learned drift f against f + d around the sine
manifold, and the two trajectories from a noisy start (spec 4.3, the authors'
``illustrative_figure.py``).

    python -m benchmarks.vector_field [--quick] [--out DIR]

The continuous toy: the expert manifold is y = sin x on [-pi, pi]. f learns the drift
(1, cos x) from 300 manifold points; d is a pure state denoiser (2 -> 2) that learns the clean
point from 300 manifold points with both coordinates perturbed by N(0, 0.3^2). Both are
2-64-64-2 ReLU MLPs trained full-batch (Adam 1e-3, 500 epochs, MSE) under seed 49. From
x0 = (-pi + N(0, 0.2), N(0, 0.2)) (NumPy's RandomState(49): the authors' start point),
Euler steps (dt 0.1, 100 steps) follow x' = f(x) ("f only") and x' = f(x) + (d(x) - x)
("f + d"). The figure is ``<out>/vector_field.png``; ``<out>/vector_field.md`` says how far
each trajectory stays from the manifold. ``--quick``: 100 epochs (a smoke run of a few seconds).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import RESULTS, refuse_quick_into_default
from benchmarks.report import md_head, md_row, pyplot
from benchmarks.sensitivity import StackedMLP, fit, relu_mlp
from sb3_decil.errors import missing_extra

SEED = 49
N_POINTS = 300
DENOISER_NOISE = 0.3
START_NOISE = 0.2
DT = 0.1
N_STEPS = 100
X_LIMIT = 1.2 * np.pi
"""The figure shows x in [-1.2 pi, 1.2 pi] and y in [-2, 2]; distances are taken there."""
PAPER_OFFSET_F = (-0.6, -0.4)
"""y - sin x of the f-only trajectory, read off the paper's figure (spec 4.3)."""


def train_fields(n_epochs: int) -> tuple[StackedMLP, np.ndarray]:
    """f (index 0) and d (index 1) trained together, independently, full batch; returns them
    and the start point x0 (2,)."""
    rng = np.random.RandomState(SEED)  # NumPy's legacy stream, as the authors seeded it
    torch.manual_seed(SEED)
    x = np.linspace(-np.pi, np.pi, N_POINTS)
    manifold = np.stack([x, np.sin(x)], axis=1)
    drift = np.stack([np.ones_like(x), np.cos(x)], axis=1)
    noisy = manifold + rng.normal(0.0, DENOISER_NOISE, manifold.shape)
    fields = StackedMLP([relu_mlp(2, 64, 64, 2), relu_mlp(2, 64, 64, 2)])
    inputs = torch.as_tensor(np.stack([manifold, noisy]), dtype=torch.float32)
    targets = torch.as_tensor(np.stack([drift, manifold]), dtype=torch.float32)
    fit(fields, inputs, targets, n_epochs, 1e-3)
    start = np.random.RandomState(SEED).normal(0.0, START_NOISE, 2) + [-np.pi, 0.0]
    return fields, start


def rollout(fields: StackedMLP, start: np.ndarray, with_denoiser: bool) -> np.ndarray:
    """(N_STEPS + 1, 2) Euler trajectory of x' = f(x) (+ d(x) - x with the denoiser)."""
    f, d = fields.state_map(0), fields.state_map(1)
    path = [start]
    for _ in range(N_STEPS):
        x = path[-1][None]
        velocity = f(x) + (d(x) - x if with_denoiser else 0.0)
        path.append(path[-1] + DT * velocity[0])
    return np.array(path)


def manifold_offsets(path: np.ndarray) -> np.ndarray:
    """y - sin x at the trajectory's points inside the figure's x range."""
    inside = np.abs(path[:, 0]) <= X_LIMIT
    return path[inside, 1] - np.sin(path[inside, 0])


def plot(path: Path, fields: StackedMLP, paths: dict[str, np.ndarray]) -> None:
    """The paper's layout: f (blue) and f + d (orange) on a 20 x 20 grid, the manifold, the
    two trajectories and the start."""
    plt = pyplot()
    if plt is None:
        raise ImportError(missing_extra("matplotlib (for Fig. 1)", "bench", "matplotlib"))

    gx, gy = np.meshgrid(np.linspace(-X_LIMIT, X_LIMIT, 20), np.linspace(-2, 2, 20))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    f_field = fields.state_map(0)(grid)
    fd_field = f_field + fields.state_map(1)(grid) - grid
    figure, axis = plt.subplots(figsize=(7, 5.6))
    for field, color, label in (
        (f_field, "#1f77b4", "f field"),
        (fd_field, "#ff7f0e", "f+d field"),
    ):
        axis.quiver(
            grid[:, 0], grid[:, 1], field[:, 0], field[:, 1], color=color, alpha=0.3,
            angles="xy", scale_units="xy", scale=4.0, label=label,
        )  # fmt: skip
    x = np.linspace(-X_LIMIT, X_LIMIT, 400)
    axis.plot(x, np.sin(x), "k", linewidth=4, label="Expert manifold")
    axis.plot(*paths["f only"].T, color="#1f77b4", linewidth=2.5, label="Trajectory (f only)")
    axis.plot(*paths["f + d"].T, color="#ff7f0e", linewidth=2.5, label="Trajectory (f+d)")
    axis.plot(*paths["f only"][0], "ko", markersize=10, label="Initial state")
    axis.set_xlim(-X_LIMIT, X_LIMIT)
    axis.set_ylim(-2, 2)
    axis.grid(alpha=0.3, linestyle="--")
    axis.legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def write_report(out: Path, paths: dict[str, np.ndarray], n_epochs: int) -> None:
    offsets = {name: manifold_offsets(p) for name, p in paths.items()}
    start = paths["f only"][0]
    paper = {
        "f only": f"{PAPER_OFFSET_F[0]} … {PAPER_OFFSET_F[1]} (below the sine)",
        "f + d": "≈ 0 (hugs the sine)",
    }
    lines = [
        "# Fig. 1: the vector field of f vs f + d around the sine manifold",
        "",
        f"Generated by `{shlex.join(sys.orig_argv)}`; the figure is `vector_field.png`.",
        "",
        "The continuous toy of spec 4.3 (the authors' `illustrative_figure.py`): f learns the",
        f"drift (1, cos x) from {N_POINTS} points of y = sin x on [-pi, pi]; d learns the clean",
        f"point from the same points perturbed by N(0, {DENOISER_NOISE}^2) in both coordinates;",
        f"both 2-64-64-2 ReLU MLPs, full batch, Adam 1e-3, {n_epochs} epochs, seed {SEED}. From",
        f"x0 = ({start[0]:.3f}, {start[1]:.3f}) (-pi + N(0, 0.2), N(0, 0.2) from NumPy's",
        f"RandomState(49), the authors' start point), {N_STEPS} Euler steps of dt = {DT}",
        "follow x' = f(x) and x' = f(x) + (d(x) - x).",
        "",
        "Distance to the manifold, y - sin x, along each trajectory at its points inside the",
        "figure (|x| <= 1.2 pi), against the paper's figure read by eye:",
        "",
        *md_head("trajectory", "points", "mean y - sin x", "mean abs(y - sin x)", "paper's figure"),
    ]
    for name, values in offsets.items():
        lines.append(
            md_row(
                name,
                str(len(values)),
                f"{values.mean():+.3f}",
                f"{np.abs(values).mean():.3f}",
                paper[name],
            )
        )
    ratio = np.abs(offsets["f + d"]).mean() / np.abs(offsets["f only"]).mean()
    lines += [
        "",
        f"With d the trajectory stays {ratio:.2f} times as far from the manifold as with f alone.",
        "",
    ]
    (out / "vector_field.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vector_field", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="100 epochs (a few seconds)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    args = parser.parse_args()
    refuse_quick_into_default(parser, args.out, RESULTS, args.quick)
    torch.set_num_threads(1)
    n_epochs = 100 if args.quick else 500
    fields, start = train_fields(n_epochs)
    paths = {name: rollout(fields, start, name == "f + d") for name in ("f only", "f + d")}
    args.out.mkdir(parents=True, exist_ok=True)
    plot(args.out / "vector_field.png", fields, paths)
    write_report(args.out, paths, n_epochs)
    print(f"wrote {args.out / 'vector_field.png'} and {args.out / 'vector_field.md'}")


if __name__ == "__main__":
    main()
