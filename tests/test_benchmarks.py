"""Smoke tests of the benchmark scripts (their full runs live in benchmarks/, not in CI)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
