"""The smoke run of every study (``make reproduce QUICK=1``), made once for the session: the
tests of each study read their own results from it instead of running the study again."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

from benchmarks.common import BENCHMARKS


class Reproduction(NamedTuple):
    out: Path
    """The results folder the smoke run wrote."""
    stdout: str


@pytest.fixture(scope="session")
def quick_reproduction(tmp_path_factory) -> Reproduction:
    """``python -m benchmarks.reproduce --quick --workers 1`` into a fresh folder (~3 min)."""
    out = tmp_path_factory.mktemp("reproduce_quick")
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.reproduce", "--quick", "--workers", "1",
         "--out", str(out)],
        cwd=BENCHMARKS.parent, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    return Reproduction(out, done.stdout)
