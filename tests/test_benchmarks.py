"""Smoke tests of the benchmark scripts (their full runs live in benchmarks/, not in CI)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.slow
def test_metaworld_noise_quick_mode_runs_and_resumes(tmp_path):
    pytest.importorskip("metaworld")
    out, data = tmp_path / "out", tmp_path / "data"
    command = [
        sys.executable,
        str(BENCHMARKS / "metaworld_noise.py"),
        "run",
        "--quick",
        "--out",
        str(out),
        "--data-dir",
        str(data),
    ]
    first = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    cells = sorted((out / "cells").glob("*.json"))
    assert len(cells) == 6  # BC and DeCIL x standard, paper and paper-jittered normalization
    cell = json.loads(cells[0].read_text())
    rows = cell["evaluations"]["mix"]
    assert [row["level"] for row in rows] == [0.0, 1e-4]
    assert all(row["n_episodes"] == 3 for row in rows)
    report = (out / "metaworld_noise.md").read_text()
    assert "drawer-close-v3" in report and "(paper, v2)" in report
    assert (out / "metaworld_noise_drawer-close-v3.png").stat().st_size > 0
    second = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0 and "6 done, 0 to run" in second.stdout


def _load_metaworld_noise():
    import importlib.util

    spec = importlib.util.spec_from_file_location("mw_noise", BENCHMARKS / "metaworld_noise.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_plan_puts_the_first_seed_first_and_filters_normalizations():
    mw = _load_metaworld_noise()
    tasks = ("drawer-close-v3", "coffee-pull-v3")
    cells = mw.plan(tasks, (0, 1), sigma_sweep=True, methods=("BC", "StableBC"))
    assert len(cells) == 2 * 2 * 3 * 2 + 2 * len(mw.SIGMA_SWEEP)
    seeds = [cell.seed for cell in cells]
    assert seeds == sorted(seeds)  # seed 0 and its sweep before any seed-1 cell
    assert len({cell.name for cell in cells}) == len(cells)
    only = mw.plan(tasks, (0,), sigma_sweep=False, methods=("BC",), normalizations=("standard",))
    assert [(c.task, c.normalization) for c in only] == [(t, "standard") for t in tasks]


def test_summary_ranks_sigmas_and_finds_the_break_level():
    mw = _load_metaworld_noise()

    def entry(mean):
        return {"mean": mean, "std_seeds": float("nan"), "sem_episodes": 1.0,
                "success_final": 1.0, "success_any": 1.0, "n_seeds": 1}  # fmt: skip

    table = {}
    for task, scale in (("drawer-close-v3", 4000.0), ("coffee-pull-v3", 2000.0)):
        for sigma in mw.SIGMA_SWEEP:
            kept = 1.0 - abs(np.log10(sigma / 0.1)) / 3  # best at 0.1 on both tasks
            for level in mw.SIGMA_LEVELS:
                value = scale if level == 0.0 else scale * kept
                table[(task, "DeCIL-sigma", "standard", sigma, "mix", level)] = entry(value)
        for level in mw.EXTENDED_LEVELS:  # BC halves its clean return from 3e-2 on
            value = scale if level < 3e-2 else scale / 3
            table[(task, "BC", "standard", None, "mix", level)] = entry(value)
    scores = mw.sigma_sweep_scores(table, ["drawer-close-v3", "coffee-pull-v3"])
    assert max(scores, key=lambda s: scores[s][0]) == 0.1
    se = np.sqrt(3 / 4000**2 + 3 / 2000**2) / 6  # episode SEM 1.0 on 3 noisy levels per task
    np.testing.assert_allclose(scores[0.1], (1.0, se, 1.0))
    del table[("coffee-pull-v3", "DeCIL-sigma", "standard", 0.5, "mix", 1e-2)]
    assert 0.5 not in mw.sigma_sweep_scores(table, ["drawer-close-v3", "coffee-pull-v3"])
    text = "\n".join(mw.summary_lines(table, ["drawer-close-v3", "coffee-pull-v3"]))
    assert "| drawer-close-v3 | BC | 4000 | 0.03 |" in text


@pytest.mark.slow
def test_oracle_protocol_quick_cell(tmp_path):
    pytest.importorskip("metaworld")
    command = [
        sys.executable,
        str(BENCHMARKS / "oracle_protocol.py"),
        "run",
        "--quick",
        "--out",
        str(tmp_path / "cells"),
        "--data-dir",
        str(tmp_path / "data"),
        "--cells",
        "drawer-close-v3:BC:paper-jittered:0",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    cell = json.loads(next((tmp_path / "cells").glob("*.json")).read_text())
    assert sorted(cell["snapshots"]) == ["10", "20"]
    oracle = [max(rows[i]["mean_return"] for rows in cell["snapshots"].values()) for i in (0, 1)]
    assert cell["oracle"] == oracle and len(cell["final"]) == 2
    assert (
        "| drawer-close-v3 | BC | paper-jittered | oracle |"
        in (tmp_path / "oracle_protocol.md").read_text()
    )
