"""The Fig. 2 study: quick mode runs, reports and resumes; the stacked trainer trains its models
independently; the verdicts compare a curve with the paper's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks import sensitivity
from benchmarks.common import load_cells
from tests.helpers import run_module


@pytest.mark.slow
def test_quick_run_writes_the_report_and_resumes(quick_reproduction):
    tmp_path = quick_reproduction.out
    for suffix in ("md", "csv", "png"):
        assert (tmp_path / f"sensitivity_ratio.{suffix}").stat().st_size > 0
    report = (tmp_path / "sensitivity_ratio.md").read_text()
    assert "## Minimum of each curve" in report and "| paper (read off) | 0.113 | 0.39 |" in report
    assert "ours, authors' code" in report and "| intersection |" in report
    cells = load_cells(tmp_path / "sensitivity" / "cells")
    assert len(cells) == 3
    toy = [c for c in cells if c["cell"]["task"] == sensitivity.TOY]
    assert toy and all(c["provenance"]["command"] for c in toy)
    for cell in toy:  # the round trained its tries together: each stores its share
        assert 0 < cell["wall_seconds"] <= cell["train_seconds_of_round"]
    csv = (tmp_path / "sensitivity_ratio.csv").read_text().splitlines()
    assert csv[0].startswith("sigma,protocol,rho_mean") and len(csv) == 1 + 3 * (
        len(sensitivity.MEASURES) + len(sensitivity.SIGMA_S_MEASURES)
    )
    second = run_module("benchmarks.sensitivity", "--quick", "--out", str(tmp_path))
    assert "training" not in second.stdout and "1 done, 0 to run" in second.stdout


def test_stacked_models_train_as_if_alone():
    def models(seeds):
        out = []
        for seed in seeds:
            torch.manual_seed(seed)
            out.append(sensitivity.bottleneck_denoiser())
        return out

    data = torch.randn(2, 64, 4, generator=torch.Generator().manual_seed(0))
    targets = data[..., :2] * 2
    stacked = sensitivity.StackedMLP(models([1, 2]))
    together = sensitivity.fit(
        stacked, data, targets, 5, 1e-3, 16,
        [torch.Generator().manual_seed(s) for s in (1, 2)],
    )  # fmt: skip
    alone = sensitivity.StackedMLP(models([2]))
    by_itself = sensitivity.fit(
        alone, data[1:], targets[1:], 5, 1e-3, 16, [torch.Generator().manual_seed(2)]
    )
    np.testing.assert_allclose(together[:, 1], by_itself[:, 0], rtol=1e-4)
    assert not np.allclose(together[:, 0], together[:, 1])
    x = np.random.default_rng(0).normal(size=(3, 4))
    np.testing.assert_allclose(stacked.state_map(1)(x), alone.state_map(0)(x), rtol=1e-4)


def test_verdicts_of_the_papers_own_curve_and_of_a_flat_one():
    paper = {s: (r, 0.0, 3) for s, r in zip(sensitivity.SIGMAS, sensitivity.PAPER_RHO, strict=True)}
    lines = sensitivity.verdicts(paper)
    assert "yes" in lines[0] and "within one grid step" in lines[1] and "agrees" in lines[2]
    assert lines[3].endswith(": 0.56") and lines[-1].endswith(
        "0.00: follows the paper's curve (<= 0.1)"
    )
    flat = {s: (1.2 - 0.01 * i, 0.0, 3) for i, s in enumerate(sensitivity.SIGMAS)}
    lines = sensitivity.verdicts(flat)
    assert "**no**" in lines[0] and "**elsewhere**" in lines[1] and "**disagrees**" in lines[2]
    assert "**does not follow it**" in lines[-1]


def test_the_toy_next_state_is_0_1_later_in_t_not_the_next_grid_point():
    states, next_states = sensitivity.sinusoid_transitions()
    assert states.shape == next_states.shape == (50, 2)
    t = (states[:, 0] + 1.5) * 3
    np.testing.assert_allclose(t[1] - t[0], 2 * np.pi / 50)
    np.testing.assert_allclose(next_states[:, 0], (t + 0.1) / 3 - 1.5)
    np.testing.assert_allclose(next_states[:, 1], np.sin(2 * (t + 0.1)), atol=1e-12)
