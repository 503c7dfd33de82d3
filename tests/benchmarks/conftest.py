"""The smoke run of every study (``make reproduce QUICK=1``), made once for the session: the
tests of each study read their own results from it instead of running the study again."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import pytest

from tests.helpers import run_module


class Reproduction(NamedTuple):
    out: Path
    """The results folder the smoke run wrote."""
    stdout: str


@pytest.fixture(scope="session")
def quick_reproduction(tmp_path_factory) -> Reproduction:
    """``python -m benchmarks.reproduce --quick --workers 1`` into a fresh folder (~3 min)."""
    out = tmp_path_factory.mktemp("reproduce_quick")
    args = ("benchmarks.reproduce", "--quick", "--workers", "1", "--out", str(out))
    return Reproduction(out, run_module(*args, timeout=1200).stdout)
