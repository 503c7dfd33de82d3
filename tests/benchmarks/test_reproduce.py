"""`make reproduce`: every study's smoke mode in one command; a failing step stops the run."""

from __future__ import annotations

import json
import statistics
import subprocess

import pytest

from benchmarks import intersection_tables, reproduce
from benchmarks.common import BENCHMARKS, cell_path
from tests.helpers import markdown_table, mean_and_std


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
    cells = [
        json.loads(p.read_text())
        for p in (tmp_path / "intersection_tables" / "cells").glob("*.json")
    ]
    trained = [c for c in cells if c["cell"]["method"] != intersection_tables.EXPERT]
    assert {c["cell"]["method"] for c in trained} == {"BC", "DeCIL-joint", "MOReL", "DART"}
    csv = (tmp_path / "intersection_tables.csv").read_text().splitlines()
    assert csv[0].startswith("n_demos,method,run,case,mean_return")
    csv_returns = {tuple(line.split(",")[1:4]): float(line.split(",")[4]) for line in csv[1:]}
    assert len(csv) == 1 + len(trained) * 2 * len(intersection_tables.CASES)  # 2 quick runs
    assert "| (paper DeCIL) |" in tables
    for case in intersection_tables.CASES:  # each entry: mean ± std [SEM] over the runs
        rows = markdown_table(tables, after=f"## {case}")
        for cell in trained:
            means = [run["cases"][case]["mean"] for run in cell["runs"]]
            sem = statistics.stdev(means) / len(means) ** 0.5
            assert rows[cell["cell"]["method"]] == [f"{mean_and_std(means)} [{sem:.2f}]"], case
            for run, mean in enumerate(means):
                key = (cell["cell"]["method"], str(run), case)
                assert csv_returns[key] == pytest.approx(mean, abs=1e-4)


def _store(results, module, cell, result):
    path = cell_path(results / module / "cells", cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))


def test_reproduction_time_sums_measured_cells_and_estimates_the_rest(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(reproduce, "RESULTS", tmp_path)
    plans = reproduce.reproduction_plans()
    metaworld = plans["metaworld_noise"]
    bc = [c for c in metaworld if c.method == "BC"]
    decil = [c for c in metaworld if c.method == "DeCIL"]
    _store(tmp_path, "metaworld_noise", bc[0], {"wall_seconds": 360.0})
    # stored before wall seconds: training plus its evaluations (30 episodes at 0.5 / s)
    rows = [{"n_episodes": 30, "episodes_per_s": 0.5}]
    _store(
        tmp_path, "metaworld_noise", decil[0], {"train_seconds": 60.0, "evaluations": {"a": rows}}
    )
    ablation = plans["ablation"]
    joint = [c for c in ablation if c.method == "JointBC"]
    _store(tmp_path, "ablation", joint[0], {"wall_seconds": 100.0})
    tables = plans["intersection_tables"][1]  # a cell of runs without its time: estimated
    _store(tmp_path, "intersection_tables", tables, {"runs": [{"train_seconds": 30.0}]})
    by_study = {r["what"].split(":")[0]: r for r in reproduce.reproduction_rows()}

    # every BC cell costs 360 s, every DeCIL cell 60 + 60 s; the rest have no time to go by
    row = by_study["`make reproduce`, metaworld_noise"]
    assert row["ours"] == f"{(360.0 * len(bc) + 120.0 * len(decil)) / 3600:.1f} process-h"
    others = len(metaworld) - len(bc) - len(decil)
    assert row["floor"] == (
        f"2 measured (0.1 h), {len(metaworld) - 2 - others} estimated "
        f"({(360.0 * (len(bc) - 1) + 120.0 * (len(decil) - 1)) / 3600:.1f} h)"
        + (f", {others} without a time to go by (not counted)" if others else "")
    )
    # the ablation's DeCIL cells borrow the MetaWorld study's; its JointBC cells its own
    row = by_study["`make reproduce`, ablation"]
    n_decil = sum(c.method == "DeCIL" for c in ablation)
    expected = (100.0 * len(joint) + 120.0 * n_decil) / 3600
    assert row["ours"] == f"{expected:.1f} process-h"
    assert "without a time" not in row["floor"]
    assert by_study["`make reproduce`, intersection_tables"]["floor"].startswith("0 measured")
    total = by_study["`make reproduce` on 2 cores (process time / 2"]
    parts = sum(float(by_study[f"`make reproduce`, {m}"]["ours"].split()[0]) for m in plans)
    assert float(total["floor"].split()[0]) == pytest.approx(parts, abs=0.15)
    assert float(total["ours"].split()[0]) == pytest.approx(parts / 2, abs=0.15)

    reproduce.main(["--estimate"])
    printed = capsys.readouterr().out
    assert "`make reproduce`, ablation: 24 cells" in printed and "h wall" in printed
