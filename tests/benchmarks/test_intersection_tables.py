"""The Intersection tables study: demos per run, DART's label budget, the quick run, resume."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from benchmarks import intersection_tables as tables


@pytest.mark.parametrize("n_demos", tables.DEMO_COUNTS)
def test_dart_gets_exactly_the_labels_of_the_other_methods(n_demos):
    initial, rounds, per_round = tables.dart_schedule(n_demos)
    assert initial >= 1 and rounds >= 1 and per_round >= 1
    assert initial + rounds * per_round == n_demos


def test_runs_have_fresh_demos_nested_across_demo_counts():
    two, five = tables.run_demos(0, 2), tables.run_demos(0, 5)
    assert two.n_episodes == 2 and five.n_episodes == 5
    np.testing.assert_array_equal(two.observations, five.select_episodes(range(2)).observations)
    other_run = tables.run_demos(1, 2)
    assert not np.array_equal(two.observations, other_run.observations)


def test_entries_are_mean_std_over_runs_and_sem():
    means = np.array([10.0, 12.0, 14.0])
    assert tables._fmt_runs(means) == "12.00 ± 2.00 [1.15]"


def test_reference_expert_follows_the_case():
    shifted = tables.reference_expert_returns("case 3", 20, seed=0)
    default = tables.reference_expert_returns("case 1", 20, seed=0)
    assert shifted.shape == default.shape == (20,)
    assert not np.allclose(shifted, default)


@pytest.mark.slow
def test_quick_run_writes_every_case_and_resumes(tmp_path):
    out = tmp_path / "intersection_tables"
    methods = ["Expert", "BC", "DeCIL-joint", "DART"]
    command = [
        sys.executable, "-m", "benchmarks.intersection_tables", "run", "--quick",
        "--out", str(out), "--methods", *methods,
    ]  # fmt: skip
    first = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert len(list((out / "cells").glob("*.json"))) == len(methods)
    report = (tmp_path / "intersection_tables.md").read_text()
    for heading in ("## case 1", "## case 2", "## case 3"):
        assert heading in report
    assert "| DeCIL-joint |" in report and "(paper DeCIL)" in report
    csv = (tmp_path / "intersection_tables.csv").read_text().splitlines()
    assert csv[0].startswith("n_demos,method,run,case,mean_return")
    assert len(csv) == 1 + 3 * 2 * 3  # 3 trained methods x 2 quick runs x 3 cases
    assert (tmp_path / "intersection_tables.png").exists()
    second = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert f"{len(methods)} done, 0 to run" in second.stdout


def test_bad_arguments_are_rejected():
    with pytest.raises(SystemExit):
        tables.main(["run", "--demos", "7"])
    with pytest.raises(SystemExit):
        tables.main(["run", "--workers", "0"])
