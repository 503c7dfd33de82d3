"""The DART/MOReL Intersection study: quick cells through the module's CLI, and the report."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from benchmarks import dart_morel
from benchmarks.common import BENCHMARKS, RESULTS
from tests.helpers import markdown_table, mean_and_std, run_module


def assert_table_recomputes_from_cells(report: str, cells: list[dict]) -> None:
    """The report's Intersection table holds, per method, the mean ± std over its seeds of
    each case's mean return, its seed count and its labels, recomputed here from ``cells``."""
    rows = markdown_table(report)
    by_method: dict[str, list[dict]] = {}
    for cell in cells:
        if cell["cell"]["task"] == "intersection":
            by_method.setdefault(cell["cell"]["method"], []).append(cell)
    assert set(rows) == set(by_method)
    for method, group in by_method.items():
        expected = [
            *(
                mean_and_std([c["results"][case]["mean"] for c in group])
                for case in dart_morel.CASES
            ),
            str(len(group)),
            str(group[0]["labels"]),
        ]
        assert rows[method][:4] == expected, method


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
    assert_table_recomputes_from_cells(report, list(cells.values()))
    for name, cell in cells.items():  # each seed's line: its own means and SEMs
        r = cell["results"]
        assert (
            f"- {cell['cell']['method']} seed 0: {r['case 1']['mean']:.2f} ± {r['case 1']['sem']:.2f}"
            f" / {r['case 2']['mean']:.2f} ± {r['case 2']['sem']:.2f}"
        ) in report, name
    assert "| MOReL | 11.64 ± 2.49 | not reported |" in report  # the paper's row, quoted


def test_committed_report_lists_every_method_with_the_numbers_of_its_cells():
    report = (RESULTS / "dart_morel.md").read_text()
    cells = [json.loads(p.read_text()) for p in (RESULTS / "dart_morel").glob("*.json")]
    assert_table_recomputes_from_cells(report, cells)
    assert set(markdown_table(report)) == set(dart_morel.METHODS)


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
