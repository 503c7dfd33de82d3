"""The speed report's derived rows: the predict overhead breakdown and the reproduction's
process time from stored cells (the timed rows are measured by ``python -m benchmarks.speed``)."""

from __future__ import annotations

import json

import pytest

from benchmarks import speed
from benchmarks.common import cell_path


def test_breakdown_shares_add_up_to_the_overhead_of_predict():
    t = {"BC": 100e-6, "raw BC": 50e-6, "BC input checks": 10e-6, "BC normalizers": 15e-6}
    rows = speed._breakdown_rows(t)
    assert [r["ratio"] for r in rows] == ["0.20", "0.30", "0.50"]
    assert [r["ours"] for r in rows] == ["10 us", "15 us", "25 us"]


def test_reproduction_time_sums_stored_cells_and_estimates_missing_ones(tmp_path, monkeypatch):
    monkeypatch.setattr(speed, "RESULTS", tmp_path)
    plans = speed.reproduction_plans()
    ablation = plans["ablation"]
    joint = [c for c in ablation if c.method == "JointBC"]
    decil = [c for c in ablation if c.method == "DeCIL"]
    stored = {joint[0]: {"wall_seconds": 360.0}, decil[0]: {"train_seconds": 720.0}}
    tables = plans["intersection_tables"][1]  # a cell of runs, timed by its runs
    stored_tables = {tables: {"runs": [{"train_seconds": 30.0}, {"train_seconds": 60.0}]}}
    for module, cells in (("ablation", stored), ("intersection_tables", stored_tables)):
        for cell, result in cells.items():
            path = cell_path(tmp_path / module / "cells", cell)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(result))
    rows = {r["what"].split(":")[0]: r for r in speed.reproduction_rows()}
    # ablation: every JointBC cell costs 360 s, every DeCIL cell 720 s
    expected = (360.0 * len(joint) + 720.0 * len(decil)) / 3600
    assert rows["`make reproduce`, ablation"]["ours"] == f"{expected:.1f} process-h"
    assert rows["`make reproduce`, ablation"]["floor"].startswith(
        f"2 stored (0.3 h), {len(ablation) - 2} estimated"
    )
    # the MetaWorld study has no stored cell: its DeCIL cells borrow the ablation's DeCIL time
    metaworld = plans["metaworld_noise"]
    assert "0 stored (0.0 h)" in rows["`make reproduce`, metaworld_noise"]["floor"]
    total = float(rows["`make reproduce` on 2 cores (process time / 2"]["floor"].split()[0])
    parts = sum(float(rows[f"`make reproduce`, {m}"]["ours"].split()[0]) for m in plans)
    assert total == pytest.approx(parts, abs=0.15)
    assert len(metaworld) > 0 and rows["`make reproduce` on 2 cores (process time / 2"][
        "goal"
    ].endswith("(not met)")


def test_peak_rss_sees_a_new_allocation():
    import numpy as np

    before = speed.peak_rss_kib()
    # an array as large as the peak so far plus 40 MiB (ones: its pages are touched), so the new
    # peak is at least 40 MiB above the old one whatever else the process holds
    block = np.ones((before * 1024 + 40 * 2**20) // 8)
    assert speed.peak_rss_kib() - before > 30 * 1024
    del block
