"""The highway-env noise study: quick mode runs, resumes and reports; crash rates count the
episodes that evaluate_under_noise counts."""

from __future__ import annotations

import subprocess
import sys

import pytest

from benchmarks import highway_intersection as study

pytest.importorskip("highway_env")


class _Recorded:
    def __init__(self, evaluations: list[list[bool]]) -> None:
        self.evaluations = evaluations


def test_crash_rates_count_each_sub_envs_first_episodes():
    # 3 episodes over 2 envs: env 0 counts 1 episode, env 1 counts 2 (run_episodes' split).
    recorders = [
        _Recorded([[True, True, True], [False]]),
        _Recorded([[False, True, False], [True, True]]),
    ]
    assert study.crash_rates(recorders, n_episodes=3) == [2 / 3, 2 / 3]


def test_quick_run_writes_cells_and_a_report_and_resumes(tmp_path):
    out = tmp_path / "highway_intersection"
    command = [
        sys.executable, "-m", "benchmarks.highway_intersection", "run", "--quick", "--out", str(out)
    ]  # fmt: skip
    first = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert len(list((out / "cells").glob("*.json"))) == len(study.QUICK_METHODS)
    report = (tmp_path / "highway_intersection.md").read_text()
    assert "## sensor" in report and "## actuator" in report and "| DeCIL |" in report
    csv = (tmp_path / "highway_intersection.csv").read_text().splitlines()
    assert csv[0].endswith(",crash_rate") and len(csv) > len(study.QUICK_METHODS)
    second = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert f"{len(study.QUICK_METHODS)} done, 0 to run" in second.stdout
