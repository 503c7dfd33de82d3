"""The context-noise selection study: a quick run stores each candidate's error and the choice."""

from __future__ import annotations

import json
import subprocess
import sys

from benchmarks.context_noise_selection import write_report
from benchmarks.robustness import BLOCKS, SELECTION_CHOICES


def test_quick_run_stores_the_errors_and_the_lower_one_as_the_choice(tmp_path):
    out = tmp_path / "context_noise_selection"
    command = [sys.executable, "-m", "benchmarks.context_noise_selection", "run", "--quick"]
    first = subprocess.run(
        [*command, "--out", str(out)], capture_output=True, text=True, timeout=600
    )
    assert first.returncode == 0, first.stderr[-3000:]
    (path,) = (out / "cells").glob("*.json")
    cell = json.loads(path.read_text())
    assert set(cell["errors"]) == set(SELECTION_CHOICES)
    assert cell["errors"][SELECTION_CHOICES[0]] != cell["errors"][SELECTION_CHOICES[1]]
    assert cell["chosen"] == min(cell["errors"], key=cell["errors"].get)
    report = (tmp_path / "context_noise_selection.md").read_text()
    assert "| intersection | 0 | " in report and cell["chosen"] in report
    second = subprocess.run(
        [*command, "--out", str(out)], capture_output=True, text=True, timeout=600
    )
    assert "1 done, 0 to run" in second.stdout


def _cell(path, content):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content))


def test_report_shows_both_choices_returns_and_counts_the_better_choices(tmp_path):
    default, ctx = SELECTION_CHOICES
    out = tmp_path / "context_noise_selection"
    for seed, chosen in ((0, default), (1, ctx), (2, ctx)):
        errors = {default: 0.1 if chosen == default else 0.3, ctx: 0.2}
        cell = {"task": "push-v3", "method": "DeCIL-select", "seed": seed}
        _cell(out / "cells" / f"{seed}.json", {"cell": cell, "errors": errors, "chosen": chosen})
    # seed 0: the default training is better clean and under noise; seed 1: ctx0.2 is better
    # under noise only; seed 2: the robustness cells are not stored yet
    returns = {(0, default): (300, 200), (0, ctx): (250, 100), (1, default): (400, 10)}
    returns[1, ctx] = (390, 300)
    for (seed, method), (clean, noisy) in returns.items():
        sensor = [{"level": level, "mean_return": clean if level == 0 else noisy} for level in
                  BLOCKS["sensor"]]  # fmt: skip
        cell = {"task": "push-v3", "method": method, "seed": seed}
        _cell(tmp_path / "robustness" / "cells" / f"{method}{seed}.json",
              {"cell": cell, "evaluations": {"sensor": sensor}})  # fmt: skip
    report = write_report(out).read_text()
    assert (
        f"| push-v3 | 0 | 0.1000 | 0.2000 | {default} | 300.00 / 250.00 | 200.00 / 100.00 |"
        in report
    )
    assert f"| push-v3 | 1 | 0.3000 | 0.2000 | {ctx} | 400.00 / 390.00 | 10.00 / 300.00 |" in report
    assert f"| push-v3 | 2 | 0.3000 | 0.2000 | {ctx} | – / – | – / – | – / – |" in report
    assert (
        "(2 (task, seed) pairs), the chosen training has the higher clean return in 1 and the higher mean return over the 6 sensor levels in 2."
        in report
    )
