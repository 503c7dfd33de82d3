"""The ablation study: its plan and its report (the paper's curves beside ours)."""

from __future__ import annotations

import json

import pytest

from benchmarks import ablation


def _cell(task: str, method: str, normalization: str, seed: int, returns: list[float]) -> dict:
    rows = [
        {"level": level, "mean_return": value, "sem_return": 1.0, "success_any": 1.0,
         "success_final": 0.5, "n_episodes": 30, "episodes_per_s": 1.0}
        for level, value in zip(ablation.LEVELS, returns, strict=True)
    ]  # fmt: skip
    cell = {"task": task, "method": method, "normalization": normalization, "seed": seed}
    return {"cell": {**cell, "sigma": None}, "evaluations": {"mix": rows}}


def test_plan_covers_every_task_method_normalization_and_seed():
    cells = ablation.plan(ablation.TASKS, seeds=3)
    assert len(cells) == 2 * 2 * 2 * 3 == len(set(cells))
    assert {c.seed for c in cells[:8]} == {0}  # seed-major: a partial run covers everything


def test_report_aggregates_seeds_and_draws_the_paper_beside(tmp_path):
    cells_dir = tmp_path / "ablation" / "cells"
    cells_dir.mkdir(parents=True)
    task = ablation.TASKS[1]
    for seed, offset in enumerate((0.0, 20.0)):
        values = [4000.0 - 100 * i + offset for i in range(len(ablation.LEVELS))]
        cell = _cell(task, "DeCIL", "standard", seed, values)
        (cells_dir / f"s{seed}.json").write_text(json.dumps(cell))
    ablation.write_report(tmp_path / "ablation")
    report = (tmp_path / "ablation.md").read_text()
    assert f"## {task}" in report
    row = next(line for line in report.splitlines() if line.startswith("| DeCIL (standard)"))
    assert "4010 ± 10 (0.50; n=2)" in row and "3310 ± 10" in row
    assert "| DeCIL (paper) | 4269 |" in report
    assert (tmp_path / f"ablation_{task}.png").exists()


def test_bad_arguments_are_rejected():
    with pytest.raises(SystemExit):
        ablation.main(["run", "--seeds", "0"])
    with pytest.raises(SystemExit):
        ablation.main(["run", "--tasks", "push-v3"])
