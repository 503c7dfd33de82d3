"""`make reproduce`: every study's smoke mode in one command; a failing step stops the run."""

from __future__ import annotations

import subprocess

import pytest

from benchmarks import intersection_tables, reproduce
from benchmarks.common import BENCHMARKS


def test_make_target_runs_the_reproduce_module_and_passes_quick():
    dry = subprocess.run(
        ["make", "-n", "reproduce", "QUICK=1"], cwd=BENCHMARKS.parent, capture_output=True,
        text=True, check=True,
    )  # fmt: skip
    assert "-m benchmarks.reproduce --quick" in dry.stdout
    full = subprocess.run(
        ["make", "-n", "reproduce"], cwd=BENCHMARKS.parent, capture_output=True, text=True,
        check=True,
    )  # fmt: skip
    assert "-m benchmarks.reproduce" in full.stdout and "--quick" not in full.stdout


def test_a_failing_step_stops_the_run_with_its_name(tmp_path):
    broken = reproduce.Step("broken study", "no_such_study", False, ("nothing.md",))
    never = reproduce.Step("never run", "vector_field", False, ("vector_field.md",))
    with pytest.raises(RuntimeError, match="broken study"):
        reproduce.reproduce(tmp_path, quick=True, workers=1, steps=[broken, never])
    assert not (tmp_path / "vector_field.md").exists()


@pytest.mark.slow
def test_quick_reproduction_writes_every_result(quick_reproduction):
    tmp_path, stdout = quick_reproduction
    for step in reproduce.STEPS:
        for name in step.outputs:
            assert step.written(tmp_path, name).exists(), name
    assert f"reproduced {len(reproduce.STEPS)} studies" in stdout
    tables = (tmp_path / "intersection_tables.md").read_text()
    for heading in ("## case 1", "## case 2", "## case 3"):
        assert heading in tables
    assert "| DeCIL-joint |" in tables and "(paper DeCIL)" in tables
    csv = (tmp_path / "intersection_tables.csv").read_text().splitlines()
    assert csv[0].startswith("n_demos,method,run,case,mean_return")
    trained = 4  # the smoke run's BC, DeCIL-joint, MOReL and DART
    assert len(csv) == 1 + trained * 2 * len(intersection_tables.CASES)  # 2 quick runs each
