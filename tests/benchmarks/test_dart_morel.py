"""The DART/MOReL Intersection study: quick cells through the module's CLI, and the report."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from benchmarks import dart_morel
from benchmarks.common import BENCHMARKS, RESULTS
from tests.helpers import run_module


def test_dart_morel_quick_run_and_report(tmp_path):
    out = tmp_path / "cells"
    command = [sys.executable, "-m", "benchmarks.dart_morel", "run", "--quick", "--out", str(out)]
    command += ["--methods", "expert", "DART", "MOReL"]
    result = subprocess.run(
        command, capture_output=True, text=True, timeout=600, cwd=BENCHMARKS.parent
    )
    assert result.returncode == 0, result.stderr[-3000:]
    cells = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}
    assert sorted(cells) == [
        "intersection__DART__standard__s0",
        "intersection__MOReL__standard__s0",
        "intersection__expert__standard__s0",
    ]
    dart = cells["intersection__DART__standard__s0"]
    assert dart["labels"] == 60  # quick: 2 demos + 1 round of 1 episode, 20 steps each
    assert [h["iteration"] for h in dart["dart_history"]] == [0]
    assert cells["intersection__MOReL__standard__s0"]["morel"]["rl_steps"] == 2048
    assert all(c["results"]["case 2"]["n"] == 10 for c in cells.values())
    report = (tmp_path / "dart_morel.md").read_text()
    assert "| MOReL |" in report and "11.64" in report  # the paper's MOReL row is quoted


def test_committed_report_lists_every_method():
    report = (RESULTS / "dart_morel.md").read_text()
    for method in dart_morel.METHODS:
        assert f"| {method} |" in report


@pytest.mark.metaworld
def test_metaworld_quick_cell_of_morel(tmp_path):
    pytest.importorskip("metaworld")
    out = tmp_path / "cells"
    run_module(
        "benchmarks.dart_morel", "run", "--quick", "--out", str(out),
        "--metaworld", "drawer-close-v3", "--methods", "MOReL",
        "--data-dir", str(tmp_path / "demos"),
    )  # fmt: skip
    cells = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}
    assert sorted(cells) == ["drawer-close-v3__MOReL__standard__s0"]
    morel = cells["drawer-close-v3__MOReL__standard__s0"]
    assert morel["morel"]["rl_steps"] == 2048 and morel["labels"] == 1000  # 2 demos x 500
    assert [row["level"] for row in morel["mix"]] == [0.0, 1e-3]
    report = (tmp_path / "dart_morel.md").read_text()
    assert "MOReL: pessimistic-MDP return" in report


def test_metaworld_methods_are_refused_on_intersection():
    command = [sys.executable, "-m", "benchmarks.dart_morel", "run", "--methods", "MOReL-fit6000"]
    result = subprocess.run(
        command, capture_output=True, text=True, timeout=120, cwd=BENCHMARKS.parent
    )
    assert result.returncode == 2 and "without --metaworld" in result.stderr
