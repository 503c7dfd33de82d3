"""The Intersection tables study: demos per run, DART's label budget, the report's entries
(its quick run is part of ``tests/benchmarks/test_reproduce.py``)."""

from __future__ import annotations

import json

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


def test_bad_arguments_are_rejected():
    with pytest.raises(SystemExit):
        tables.main(["run", "--demos", "7"])
    with pytest.raises(SystemExit):
        tables.main(["run", "--workers", "0"])


def _cell(method: str, means: list[float]) -> dict:
    runs = [
        {
            "run": run,
            "train_seconds": 1.0,
            "cases": {case: {"mean": mean, "sem": 0.1, "n": 200} for case in tables.CASES},
        }
        for run, mean in enumerate(means)
    ]
    cell = {"task": "10demos", "method": method, "normalization": "standard", "seed": 0}
    return {"cell": {**cell, "sigma": None}, "batched": False, "runs": runs}


def test_report_pairs_each_method_with_bc_run_by_run(tmp_path):
    cells = tmp_path / "intersection_tables" / "cells"
    cells.mkdir(parents=True)
    bc, decil = [10.0, 14.0, 12.0], [11.0, 15.5, 12.5]  # spread over runs, but always ahead
    for method, means in (("BC", bc), ("DeCIL", decil)):
        (cells / f"{method}.json").write_text(json.dumps(_cell(method, means)))
    tables.write_report(tmp_path / "intersection_tables")
    report = (tmp_path / "intersection_tables.md").read_text()
    assert "| BC | 12.00 ± 2.00 [1.15] |" in report
    assert "| DeCIL | +1.00 ± 0.29 / +1.00 ± 0.29 / +1.00 ± 0.29 |" in report
    assert "DART at 10 demos" in report  # the cells not run yet are named
