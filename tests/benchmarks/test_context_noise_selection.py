"""The context-noise selection study: a quick run stores each candidate's error and the choice."""

from __future__ import annotations

import json
import subprocess
import sys

from benchmarks.robustness import SELECTION_CHOICES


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
