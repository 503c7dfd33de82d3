"""Fig. 2 of the paper: the sensitivity-reduction ratio rho against the denoiser's noise sigma on
the sinusoid toy, computed as the paper defines it and as the authors' code computed it, and
the same measurement (:func:`sb3_decil.decil_sensitivity_ratio`) on trained Intersection and
MetaWorld DeCIL policies.

    python -m benchmarks.sensitivity [--quick] [--out DIR]

The toy follows the authors' ``experiment_bc.py`` (spec 4.1-4.2): 50 transitions along
(t/3 - 1.5, sin 2t); f a 2-64-64-2 ReLU MLP trained once (seed 7, Adam 1e-3, batch 32, 300
epochs); for each sigma in linspace(0.005, 0.2, 10), denoisers d([x_t, x_{t+1} + sigma N(0, I)])
-> x_{t+1} with a 2-unit ReLU bottleneck (Adam 1e-4, batch 32, 300 epochs) on 50 noisy copies
of each transition, seeds 42, 43, ... until 3 have a final loss <= 1e-3 (at most 20 tries).
Every try is a resumable cell (``<out>/sensitivity/cells/``); results in
``<out>/sensitivity_ratio.{md,csv,png}``. ``--quick`` (~1 min): 3 sigmas, 1 try each with 20
epochs and no rejection, Intersection only with 3 demos.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from benchmarks.common import (
    DATA_DIR,
    RESULTS,
    Cell,
    Finished,
    add_allow_dirty,
    cell_path,
    dirty_allowed,
    legacy_lines,
    load_cells,
    provenance,
    refuse_dirty_run,
    refuse_quick_into_default,
    run_cells,
    store_finished,
)
from benchmarks.report import md_head, md_row, pyplot
from sb3_decil import DeCIL, Demos, IntersectionExpert, decil_sensitivity_ratio, sensitivity_ratio

SIGMAS = tuple(float(s) for s in np.linspace(0.005, 0.2, 10))
"""The denoiser's training noise std, the x axis of Fig. 2."""
PAPER_RHO = (0.95, 0.81, 0.75, 0.52, 0.46, 0.39, 0.46, 0.46, 0.48, 0.45)
"""The paper's curve at :data:`SIGMAS`, read off its figure (spec 4.2); minimum 0.39 at 0.113."""
ACCEPTED_PER_SIGMA = 3
MAX_TRIES = 20
FIRST_SEED = 42
LOSS_THRESHOLD = 1e-3
"""A denoiser is kept when the mean of its last 10 epoch losses is at most this."""
F_SEED = 7
RADIUS = 0.05
"""The authors' perturbation: radius of the disk (r ~ U(0, RADIUS)), 5 points, 20 draws each."""
PAPER_SIGMA_S = 0.02
"""The paper leaves sigma_s open; 0.02 gives a Gaussian perturbation whose mean norm (0.025)
equals the mean radius of the authors' disk."""
N_SAMPLES = 20
TOY = "sinusoid"
TASK_VARIANTS = {
    "DeCIL": {},
    "DeCIL-residual-next_state": {"residual": "next_state"},
    "DeCIL-residual-none": {"residual": "none"},
}
"""The default DeCIL, and (Intersection only) its other residuals: the paper's x = y - eps(x, y)
and the authors' direct output."""
TASK_CELLS = (
    ("intersection", "DeCIL"),
    ("drawer-close-v3", "DeCIL"),
    ("intersection", "DeCIL-residual-next_state"),
    ("intersection", "DeCIL-residual-none"),
)
QUICK_SUFFIX = "-quick"
TASK_SIGMAS = (0.05, 0.1, 0.2, 0.5)
"""Perturbation stds on the trained policies, in their normalized units (1 = a dim's demo std)."""
PROTOCOLS = ("paper", "authors_code")
UNPERTURBED = "unperturbed"
"""The diagnostic beside the two protocols: mean ||d(x, f(x)) - x'|| / mean ||f(x) - x'|| at
the clean training states, i.e. how much d shrinks f's own error without any perturbation."""
MEASURES = (*PROTOCOLS, UNPERTURBED)
OTHER_SIGMA_S = (0.005, 0.05)
"""Further sigma_s of the paper's definition, to show that its curve does not hinge on 0.02."""
SIGMA_S_MEASURES = tuple(f"paper, sigma_s={value:g}" for value in OTHER_SIGMA_S)
LABELS = {
    "paper": "ours, paper's definition",
    "authors_code": "ours, authors' code",
    UNPERTURBED: "ours, no perturbation (f's error at the data)",
}


# ---------------------------------------------------------------------- the toy
def relu_mlp(*widths: int) -> nn.Sequential:
    """Linear-ReLU-...-Linear through ``widths`` (e.g. 2, 64, 64, 2), PyTorch's default init."""
    layers: list[nn.Module] = []
    for i, (width_in, width_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(width_in, width_out))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class StackedMLP(nn.Module):
    """``M`` independent MLPs of one shape (Linear layers, ReLU after all but the last) run as
    one: inputs (M, B, in) -> outputs (M, B, out). Built from the per-model modules, so each
    keeps the initialization its own seed gave it."""

    def __init__(self, models: Sequence[nn.Sequential]) -> None:
        super().__init__()
        layers = [[m for m in model if isinstance(m, nn.Linear)] for model in models]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([model[i].weight.detach().T for model in layers]))
            for i in range(len(layers[0]))
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.stack([model[i].bias.detach()[None] for model in layers]))
            for i in range(len(layers[0]))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = torch.relu(x)
        return x

    def state_map(self, index: int) -> Callable[[np.ndarray], np.ndarray]:
        """Model ``index`` as an (N, in) -> (N, out) NumPy function, without gradients."""

        def apply(x: np.ndarray) -> np.ndarray:
            batch = torch.as_tensor(x, dtype=torch.float32)[None]
            with torch.no_grad():
                for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
                    batch = torch.baddbmm(bias[index : index + 1], batch, weight[index : index + 1])
                    if i < len(self.weights) - 1:
                        batch = torch.relu(batch)
            return batch[0].numpy()

        return apply


def fit(
    model: StackedMLP,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    n_epochs: int,
    learning_rate: float,
    batch_size: int | None = None,
    generators: Sequence[torch.Generator] = (),
) -> np.ndarray:
    """Adam on each model's MSE (inputs (M, N, in), targets (M, N, out)); the models train
    independently (the summed loss has per-model gradients, Adam is elementwise). Each model
    reshuffles every epoch with its own generator; ``batch_size`` None: full batch.
    Returns (n_epochs, M) mean batch losses."""
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate, fused=True)
    n_models, n = inputs.shape[:2]
    size = n if batch_size is None else batch_size
    rows_of_model = torch.arange(n_models)[:, None]
    losses = np.empty((n_epochs, n_models))
    for epoch in range(n_epochs):
        if batch_size is None:
            order = torch.arange(n).expand(n_models, n)
        else:
            order = torch.stack([torch.randperm(n, generator=g) for g in generators])
        total = torch.zeros(n_models)
        starts = range(0, n, size)
        for start in starts:
            rows = order[:, start : start + size]
            error = model(inputs[rows_of_model, rows]) - targets[rows_of_model, rows]
            per_model = error.pow(2).mean(dim=(1, 2))
            optimizer.zero_grad()
            per_model.sum().backward()
            optimizer.step()
            total += per_model.detach()
        losses[epoch] = (total / len(starts)).numpy()
    return losses


def sinusoid_transitions() -> tuple[np.ndarray, np.ndarray]:
    """(50, 2) states (t/3 - 1.5, sin 2t), t = 0 .. 2 pi (exclusive), and their next states at
    t + 0.1 (not the next grid point)."""
    t = np.linspace(0, 2 * np.pi, 51)[:-1]
    states = np.stack([t / 3 - 1.5, np.sin(2 * t)], axis=1)
    next_states = np.stack([(t + 0.1) / 3 - 1.5, np.sin(2 * (t + 0.1))], axis=1)
    return states, next_states


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(array, dtype=torch.float32)


def train_dynamics(states: np.ndarray, next_states: np.ndarray, n_epochs: int) -> StackedMLP:
    """The authors' f: 2-64-64-2 ReLU, seed 7, Adam 1e-3, batch 32 (few epochs on purpose:
    'keep num_epochs low to ensure bc has covariate-shift problem')."""
    torch.manual_seed(F_SEED)
    f = StackedMLP([relu_mlp(2, 64, 64, 2)])
    generator = torch.Generator().manual_seed(F_SEED)
    fit(f, _tensor(states)[None], _tensor(next_states)[None], n_epochs, 1e-3, 32, [generator])
    return f


def bottleneck_denoiser() -> nn.Sequential:
    """The authors' d: [x_t, noisy x_{t+1}] (4) -> 64 -> 2 (ReLU bottleneck) -> 64 -> 2."""
    return nn.Sequential(
        nn.Linear(4, 64), nn.ReLU(), nn.Linear(64, 2), nn.ReLU(),
        nn.Linear(2, 64), nn.ReLU(), nn.Linear(64, 2),
    )  # fmt: skip


NOISY_COPIES = 50
"""Noisy samples of each transition in d's data set (2500 rows)."""


def train_denoisers(tries: Sequence[Cell], n_epochs: int) -> tuple[StackedMLP, np.ndarray]:
    """One denoiser per try (its ``sigma`` and ``seed``), trained together but independently:
    50 noisy copies of each transition (noise on x_{t+1} only), Adam 1e-4, batch 32. Each
    try's seed draws its weights, its noise and its batch order. Returns the stack and each
    denoiser's mean loss over its last 10 epochs (the rejection criterion)."""
    states, next_states = sinusoid_transitions()
    contexts = np.repeat(states, NOISY_COPIES, axis=0)
    targets = np.repeat(next_states, NOISY_COPIES, axis=0)
    inputs, models = [], []
    for cell in tries:
        torch.manual_seed(cell.seed)
        models.append(bottleneck_denoiser())
        noise = np.random.default_rng(cell.seed).normal(size=targets.shape)
        inputs.append(np.concatenate([contexts, targets + cell.sigma * noise], axis=1))
    generators = [torch.Generator().manual_seed(cell.seed) for cell in tries]
    d = StackedMLP(models)
    stacked_targets = _tensor(targets)[None].expand(len(tries), -1, -1)
    losses = fit(d, _tensor(np.stack(inputs)), stacked_targets, n_epochs, 1e-4, 32, generators)
    return d, losses[-10:].mean(axis=0)


def toy_ratios(
    f: Callable[[np.ndarray], np.ndarray], d: Callable[[np.ndarray], np.ndarray], seed: int
) -> dict[str, dict[str, float]]:
    """rho of d over f on the 50 training transitions (seeded by ``seed``): both protocols, the
    paper's at :data:`OTHER_SIGMA_S` too, and the no-perturbation ratio."""
    states, next_states = sinusoid_transitions()

    def denoiser(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return d(np.concatenate([x, y], axis=1))

    settings = {
        "paper": {"sigma": PAPER_SIGMA_S, "protocol": "paper"},
        "authors_code": {"sigma": RADIUS, "protocol": "authors_code"},
        **{
            name: {"sigma": value, "protocol": "paper"}
            for name, value in zip(SIGMA_S_MEASURES, OTHER_SIGMA_S, strict=True)
        },
    }
    predicted = f(states)
    error_f = np.linalg.norm(predicted - next_states, axis=1).mean()
    error_fd = np.linalg.norm(denoiser(states, predicted) - next_states, axis=1).mean()
    ratios = {UNPERTURBED: {"rho": float(error_fd / error_f), "s_f": error_f, "s_fd": error_fd}}
    for name, kwargs in settings.items():
        result = sensitivity_ratio(
            f, denoiser, states, next_states, n_samples=N_SAMPLES, seed=seed, **kwargs
        )
        ratios[name] = {
            "rho": result.ratio,
            "s_f": result.sensitivity_f,
            "s_fd": result.sensitivity_fd,
        }
    return ratios


def run_toy(
    cell_dir: Path,
    method: str,
    sigmas: Sequence[float],
    accepted: int,
    max_tries: int,
    n_epochs: int,
    threshold: float,
    allow_dirty: bool = False,
) -> None:
    """For each sigma, tries seeds 42, 43, ... until ``accepted`` are kept (or ``max_tries``),
    in rounds: each round trains, together, the tries every unfinished sigma still needs, and
    stores each as a cell ``<cell_dir>/<cell.name>.json`` (``wall_seconds``: its share of the
    round, ``train_seconds_of_round``: the round's), so a rerun skips them. ``method`` names
    the cells (the quick run's differ from the full run's); ``allow_dirty``: store them from
    uncommitted code (:func:`benchmarks.common.provenance`)."""
    f = train_dynamics(*sinusoid_transitions(), 300).state_map(0)
    origin = provenance(allow_dirty)
    while True:
        tries = []
        for sigma in sigmas:
            cells = [Cell(TOY, method, "none", FIRST_SEED + k, sigma) for k in range(max_tries)]
            done = [c for c in cells if cell_path(cell_dir, c).exists()]
            kept = sum(json.loads(cell_path(cell_dir, c).read_text())["accepted"] for c in done)
            todo = cells[len(done) :][: max(accepted - kept, 0)]
            tries += todo
        if not tries:
            return
        print(f"training {len(tries)} denoisers together", flush=True)
        start = time.perf_counter()
        d, final_losses = train_denoisers(tries, n_epochs)
        seconds = time.perf_counter() - start
        for index, (cell, loss) in enumerate(zip(tries, final_losses, strict=True)):
            result = {
                "cell": cell.__dict__,
                "final_loss": float(loss),
                "accepted": bool(loss <= threshold),
                "train_seconds_of_round": seconds,
                "ratios": toy_ratios(f, d.state_map(index), cell.seed),
            }
            share = seconds / len(tries)
            store_finished(cell_dir, Finished.computed(cell, result, share, origin))
        print(f"{len(tries)} tries in {seconds:.0f} s", flush=True)


# ---------------------------------------------------------------------- trained policies
def task_demos(task: str, n_demos: int) -> Demos:
    """10 (quick: 3) expert demos: Intersection case 1, or a MetaWorld task's scripted expert."""
    if task == "intersection":
        import gymnasium as gym

        from sb3_decil.envs import INTERSECTION_ID

        return Demos.collect(gym.make(INTERSECTION_ID), IntersectionExpert(), n_demos, seed=0)
    from sb3_decil.envs.metaworld import collect_metaworld_demos

    return collect_metaworld_demos(task, n_demos, seed=0, data_dir=DATA_DIR)


def run_task_cell(cell: Cell, quick: bool) -> dict[str, Any]:
    """Train the cell's DeCIL (:data:`TASK_VARIANTS`) on the task's demos, measure rho on them
    at :data:`TASK_SIGMAS`."""
    demos = task_demos(cell.task, 3 if quick else 10)
    from gymnasium import spaces

    box = functools.partial(spaces.Box, -np.inf, np.inf, dtype=np.float32)
    kwargs = TASK_VARIANTS[cell.method.removesuffix(QUICK_SUFFIX)]
    policy = DeCIL(box((demos.obs_dim,)), box((demos.act_dim,)), seed=cell.seed, **kwargs)
    start = time.perf_counter()
    policy.learn_from_demos(demos, n_epochs=20 if quick else None)
    train_seconds = time.perf_counter() - start
    rows = []
    for sigma in TASK_SIGMAS:
        for protocol in PROTOCOLS:
            result = decil_sensitivity_ratio(policy, demos, sigma, protocol=protocol, seed=0)
            rows.append(
                {
                    "sigma": sigma,
                    "protocol": protocol,
                    "rho": result.ratio,
                    "s_f": result.sensitivity_f,
                    "s_fd": result.sensitivity_fd,
                }
            )
    return {
        "cell": cell.__dict__,
        "n_transitions": len(demos),
        "train_seconds": train_seconds,
        "ratios": rows,
    }


# ---------------------------------------------------------------------- report
def toy_curves(cells: list[dict[str, Any]]) -> dict[str, dict[float, tuple[float, float, int]]]:
    """measure (:data:`MEASURES`, :data:`SIGMA_S_MEASURES`) -> sigma -> (mean rho, std rho, n)
    over the accepted tries."""
    curves: dict[str, dict[float, tuple[float, float, int]]] = {}
    for protocol in (*MEASURES, *SIGMA_S_MEASURES):
        by_sigma: dict[float, list[float]] = {}
        for c in cells:
            if c["accepted"] and protocol in c["ratios"]:
                by_sigma.setdefault(c["cell"]["sigma"], []).append(c["ratios"][protocol]["rho"])
        curves[protocol] = {
            sigma: (float(np.mean(v)), float(np.std(v)), len(v))
            for sigma, v in sorted(by_sigma.items())
        }
    return curves


def curve_minimum(curve: dict[float, tuple[float, float, int]]) -> tuple[float, float]:
    """(sigma, mean rho) where the curve is lowest."""
    sigma = min(curve, key=lambda s: curve[s][0])
    return sigma, curve[sigma][0]


def verdicts(curve: dict[float, tuple[float, float, int]]) -> list[str]:
    """How a curve compares with the paper's, in the three claims the paper makes of Fig. 2."""
    sigmas = sorted(curve)
    means = [curve[s][0] for s in sigmas]
    sigma_min, rho_min = curve_minimum(curve)
    paper = dict(zip(SIGMAS, PAPER_RHO, strict=True))
    step = SIGMAS[1] - SIGMAS[0]
    lines = [
        f"rho < 1 at every sigma (the paper: yes): {'yes' if max(means) < 1 else '**no**'} "
        f"(max {max(means):.2f})",
        f"minimum at sigma = {sigma_min:.3f} (rho {rho_min:.2f}; the paper: 0.113, 0.39): "
        + (
            "within one grid step of the paper's"
            if abs(sigma_min - 0.1133) <= step * 1.01
            else "**elsewhere**"
        ),
        f"value at the minimum (the paper: 0.39): {rho_min:.2f}, "
        + ("agrees (within 0.1)" if abs(rho_min - 0.39) <= 0.1 else "**disagrees**"),
        f"depth of the dip, rho at the smallest sigma minus the minimum (the paper: 0.56): "
        f"{means[0] - rho_min:.2f}",
        f"rise after the minimum (the paper: to ~0.46): rho at sigma = {sigmas[-1]:.3f} is "
        f"{means[-1]:.2f}, {means[-1] - rho_min:+.2f} from the minimum",
    ]
    common = [s for s in sigmas if any(abs(s - p) < 1e-9 for p in paper)]
    if common:
        gap = np.mean(
            [abs(curve[s][0] - paper[min(paper, key=lambda p: abs(p - s))]) for s in common]
        )
        lines.append(
            f"mean |ours - paper| over {len(common)} sigma(s): {gap:.2f}: "
            + ("follows the paper's curve (<= 0.1)" if gap <= 0.1 else "**does not follow it**")
        )
    return lines


def what_the_code_measured(curves: dict[str, dict[float, tuple[float, float, int]]]) -> list[str]:
    """How close each protocol's curve is to the no-perturbation error ratio."""
    if not curves[UNPERTURBED]:
        return []
    lines = [
        "### Why the two definitions differ",
        "",
        "Both sensitivities contain f's own error at the data point, ||f(x_t) - x_{t+1}||, which",
        "d shrinks too (the no-perturbation column). The authors' code divides every distance by",
        "the perturbation's radius r ~ U(0, 0.05), often near 0, which weighs that error by 1/r;",
        "the paper's definition does not divide, so the perturbation's own effect weighs more.",
        "Distance of each curve from the no-perturbation ratio (mean over sigma of |difference|):",
        "",
    ]
    for protocol in PROTOCOLS:
        common = sorted(set(curves[protocol]) & set(curves[UNPERTURBED]))
        gap = np.mean([abs(curves[protocol][s][0] - curves[UNPERTURBED][s][0]) for s in common])
        lines.append(f"- {LABELS[protocol]}: {gap:.2f}")
    return [*lines, ""]


def other_sigma_s(curves: dict[str, dict[float, tuple[float, float, int]]]) -> list[str]:
    """The paper's definition at the other sigma_s: each curve's range and minimum."""
    measured = [m for m in SIGMA_S_MEASURES if curves.get(m)]
    if not measured:
        return []
    lines = [
        "### The paper's definition at other sigma_s",
        "",
        *md_head(
            "sigma_s", "rho at the smallest sigma", "minimum (sigma)", "rho at the largest sigma"
        ),
    ]
    for name in ("paper", *measured):
        curve = curves[name]
        sigma_min, rho_min = curve_minimum(curve)
        sigma_s = PAPER_SIGMA_S if name == "paper" else OTHER_SIGMA_S[SIGMA_S_MEASURES.index(name)]
        lines.append(
            md_row(
                f"{sigma_s:g}",
                f"{curve[min(curve)][0]:.2f}",
                f"{rho_min:.2f} ({sigma_min:.3f})",
                f"{curve[max(curve)][0]:.2f}",
            )
        )
    lines += [
        "",
        "As sigma_s -> 0 the paper's definition becomes the per-state ratio of f's and d's errors",
        "at the data (the no-perturbation column, averaged per state); as sigma_s grows it weighs",
        "the perturbation's own effect more.",
    ]
    return [*lines, ""]


def _fmt(entry: tuple[float, float, int] | None) -> str:
    return "–" if entry is None else f"{entry[0]:.2f} ± {entry[1]:.2f} (n={entry[2]})"


def write_report(
    out: Path, toy_cells: list[dict[str, Any]], task_cells: list[dict[str, Any]], quick: bool
) -> None:
    """``sensitivity_ratio.{md,csv,png}`` in ``out`` from the stored cells."""
    curves = toy_curves(toy_cells)
    sigmas = sorted({c["cell"]["sigma"] for c in toy_cells})
    paper = dict(zip(SIGMAS, PAPER_RHO, strict=True))
    command = toy_cells[0]["provenance"]["command"] if toy_cells else "–"
    lines = [
        "# Fig. 2: sensitivity-reduction ratio vs the denoiser's noise (sinusoid toy)",
        "",
        f"Generated by `{command}` from the cells under `sensitivity/` beside this file (each",
        "records its command, commit and versions; a rerun skips finished cells).",
        "",
        "Setup (spec 4.1-4.2, the authors' `experiment_bc.py`): 50 transitions along",
        "(t/3 - 1.5, sin 2t) -> t + 0.1; f a 2-64-64-2 ReLU MLP trained once (seed 7, Adam 1e-3,",
        "batch 32, 300 epochs) and shared by every sigma; per sigma, bottleneck denoisers",
        "([x_t, x_{t+1} + sigma N(0, I)] -> 64 -> 2 (ReLU) -> 64 -> x_{t+1}; Adam 1e-4, batch 32,",
        "300 epochs, 50 noisy copies per transition) with seeds 42, 43, ... until 3 reach a final",
        f"loss (mean of the last 10 epochs) <= {LOSS_THRESHOLD:g}, at most {MAX_TRIES} tries."
        + (" **Quick run: 20 epochs, 1 try, no rejection.**" if quick else ""),
        "The tries of all sigmas train together as one stacked network (independent weights,",
        "data, batch order and Adam state per try). rho is then computed",
        "",
        f"- **as the paper defines it**: eta ~ N(0, sigma_s^2 I) with sigma_s = {PAPER_SIGMA_S:g} "
        "(the paper",
        "  leaves it open; this matches the mean size of the authors' perturbation), "
        f"{N_SAMPLES} draws at",
        "  each of the 50 training states, rho per state, averaged over the states;",
        f"- **as the authors' code did**: 5 random training states, {N_SAMPLES} points each in a "
        f"disk of radius {RADIUS:g}",
        "  (r ~ U(0, 0.05)), every distance divided by r, rho = ratio of the mean sensitivities.",
        "",
        "Both use the same f and d; the rows are the mean ± std over the accepted seeds (the",
        "paper's band). The paper's values are read off its figure (spec 4.2).",
        "",
        *legacy_lines([*toy_cells, *task_cells]),
        *md_head("sigma", "paper (read off)", *(LABELS[p] for p in MEASURES), "tries (rejected)"),
    ]
    for sigma in sigmas:
        tries = [c for c in toy_cells if c["cell"]["sigma"] == sigma]
        rejected = sum(not c["accepted"] for c in tries)
        reference = next((v for s, v in paper.items() if abs(s - sigma) < 1e-9), None)
        lines.append(
            md_row(
                f"{sigma:.4f}",
                "–" if reference is None else f"{reference:.2f}",
                *(_fmt(curves[p].get(sigma)) for p in MEASURES),
                f"{len(tries)} ({rejected})",
            )
        )
    n_rejected = sum(not c["accepted"] for c in toy_cells)
    lines += [
        "",
        f"Rejected by the loss rule: {n_rejected} of {len(toy_cells)} denoisers.",
        "",
        "## Minimum of each curve",
        "",
        *md_head("curve", "sigma at the minimum", "rho at the minimum"),
        md_row("paper (read off)", "0.113", "0.39"),
    ]
    for protocol in MEASURES:
        if curves[protocol]:
            sigma_min, rho_min = curve_minimum(curves[protocol])
            lines.append(md_row(LABELS[protocol], f"{sigma_min:.3f}", f"{rho_min:.2f}"))
    lines.append("")
    for protocol in PROTOCOLS:
        if curves[protocol]:
            lines += [f"### {LABELS[protocol]} vs the paper", ""]
            lines += [f"- {line}" for line in verdicts(curves[protocol])] + [""]
    lines += what_the_code_measured(curves)
    lines += other_sigma_s(curves)
    lines += task_section(task_cells, quick)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sensitivity_ratio.md").write_text("\n".join(lines) + "\n")
    csv = ["sigma,protocol,rho_mean,rho_std,n_accepted,paper_rho"]
    for protocol, curve in curves.items():
        for sigma, (mean, std, n) in curve.items():
            reference = next((f"{v:g}" for s, v in paper.items() if abs(s - sigma) < 1e-9), "")
            csv.append(f"{sigma:.6g},{protocol},{mean:.6g},{std:.6g},{n},{reference}")
    (out / "sensitivity_ratio.csv").write_text("\n".join(csv) + "\n")
    plot(out / "sensitivity_ratio.png", curves)


def task_section(task_cells: list[dict[str, Any]], quick: bool) -> list[str]:
    """The markdown of the trained policies' ratios."""
    if not task_cells:
        return []
    lines = [
        "## Contraction of trained DeCIL policies",
        "",
        "`sb3_decil.decil_sensitivity_ratio(policy, demos, sigma)` on a `DeCIL` (one seed; the",
        'default, and on Intersection also with `residual="next_state"` and `"none"`)',
        f"trained on {'3 (quick run: 20 epochs)' if quick else '10'} expert demos of each task",
        "(Intersection case 1: `Demos.collect(env, IntersectionExpert(), 10, seed=0)`; MetaWorld:",
        "`collect_metaworld_demos(task, 10, seed=0)`) with its default epochs, measured on those",
        "demos. sigma is in the policy's **normalized units** (1 = a dim's demo std; every dim is",
        "perturbed, also those constant in the demos, such as MetaWorld's zero padding, whose unit",
        "is `std_floor` = 0.01 raw). Paper protocol: eta ~ N(0, sigma^2 I) at every demo state, 20",
        "draws; authors' code:",
        "5 states, radius sigma. S_f, S_fd: mean sensitivities (normalized units; per unit radius",
        "for the authors' code).",
        "",
        *md_head(
            "task",
            "policy",
            "transitions",
            "sigma",
            "rho (paper)",
            "S_f",
            "S_fd",
            "rho (authors' code)",
        ),
    ]
    for cell in task_cells:
        by_key = {(r["sigma"], r["protocol"]): r for r in cell["ratios"]}
        for sigma in sorted({r["sigma"] for r in cell["ratios"]}):
            paper, code = by_key[(sigma, "paper")], by_key[(sigma, "authors_code")]
            lines.append(
                md_row(
                    cell["cell"]["task"],
                    cell["cell"]["method"],
                    str(cell["n_transitions"]),
                    f"{sigma:g}",
                    f"{paper['rho']:.3f}",
                    f"{paper['s_f']:.3g}",
                    f"{paper['s_fd']:.3g}",
                    f"{code['rho']:.3f}",
                )
            )
    lines.append("")
    for cell in task_cells:
        paper = [r["rho"] for r in cell["ratios"] if r["protocol"] == "paper"]
        verdict = (
            "d contracts perturbations of f's input at every sigma"
            if max(paper) < 1
            else "d amplifies perturbations of f's input at every sigma"
            if min(paper) > 1
            else "d contracts at some sigmas and amplifies at others"
        )
        lines.append(
            f"- {cell['cell']['task']} ({cell['cell']['method']}): rho (paper) "
            f"{min(paper):.2f} to {max(paper):.2f}: {verdict}."
        )
    if all(r["rho"] > 1 for cell in task_cells for r in cell["ratios"] if r["protocol"] == "paper"):
        lines += [
            "",
            "None of these denoisers contracts perturbations of f's input in the paper's sense",
            "(rho > 1 throughout), unlike the toy's. With the default `residual=\"state\"`, d's",
            "state output is x_t + a correction, so a perturbation of x_t reaches it one-to-one",
            "unless the correction cancels it; f is free to be flatter than that.",
        ]
    return [*lines, ""]


def plot(path: Path, curves: dict[str, dict[float, tuple[float, float, int]]]) -> None:
    """Our curves with their ±1 std bands beside the paper's (dashed)."""
    plt = pyplot()
    if plt is None:
        return
    figure, axis = plt.subplots(figsize=(6.5, 3.8))
    axis.plot(SIGMAS, PAPER_RHO, "k--", marker="s", label="paper (read off its Fig. 2)")
    styles = {"paper": ("tab:blue", "-"), "authors_code": ("tab:orange", "-"), UNPERTURBED: (
        "tab:grey", ":")}  # fmt: skip
    for protocol, (color, linestyle) in styles.items():
        curve = curves[protocol]
        if not curve:
            continue
        x = np.array(sorted(curve))
        mean = np.array([curve[s][0] for s in x])
        std = np.array([curve[s][1] for s in x])
        axis.plot(x, mean, color=color, linestyle=linestyle, marker="o", label=LABELS[protocol])
        axis.fill_between(x, mean - std, mean + std, color=color, alpha=0.2)
    axis.axhline(1.0, color="grey", linewidth=0.8)
    axis.set_xlabel("denoiser's training noise std sigma")
    axis.set_ylabel("sensitivity reduction ratio rho")
    axis.set_title("Sinusoid toy: rho = S_fd / S_f (mean ± std over accepted seeds)", fontsize=9)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sensitivity", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="smoke run (~1 min)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    add_allow_dirty(parser)
    args = parser.parse_args()
    refuse_quick_into_default(parser, args.out, RESULTS, args.quick)
    refuse_dirty_run(parser, dirty_allowed(args))
    torch.set_num_threads(1)
    toy_dir, task_dir = (args.out / "sensitivity" / name for name in ("cells", "tasks"))
    for folder in (toy_dir, task_dir):
        folder.mkdir(parents=True, exist_ok=True)
    suffix = QUICK_SUFFIX if args.quick else ""
    toy_method = "bottleneck-denoiser" + suffix
    if args.quick:
        run_toy(toy_dir, toy_method, SIGMAS[::4], 1, 1, n_epochs=20, threshold=float("inf"),
                allow_dirty=dirty_allowed(args))  # fmt: skip
    else:
        run_toy(
            toy_dir, toy_method, SIGMAS, ACCEPTED_PER_SIGMA, MAX_TRIES, n_epochs=300,
            threshold=LOSS_THRESHOLD, allow_dirty=dirty_allowed(args),
        )  # fmt: skip
    task_cells = [
        Cell(task, method + suffix, "standard", 0)
        for task, method in (TASK_CELLS[:1] if args.quick else TASK_CELLS)
    ]
    run_cells(
        task_cells,
        functools.partial(run_task_cell, quick=args.quick),
        task_dir,
        allow_dirty=dirty_allowed(args),
    )
    names = {cell.name for cell in task_cells}
    write_report(
        args.out,
        [c for c in load_cells(toy_dir) if c["cell"]["method"] == toy_method],
        [c for c in load_cells(task_dir) if Cell(**c["cell"]).name in names],
        args.quick,
    )
    print(f"wrote {args.out / 'sensitivity_ratio.md'}")


if __name__ == "__main__":
    main()
