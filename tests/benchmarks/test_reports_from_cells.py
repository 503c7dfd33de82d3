"""The committed robustness, intersection_tables and dart_morel reports are exactly what their
committed cells give: each report is regenerated from copies of its cells and compared byte for
byte (a hand edit, a stale report or a changed aggregation fails here)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from benchmarks import dart_morel, intersection_tables, robustness
from benchmarks.common import RESULTS


def _copy(source: Path, target: Path) -> None:
    if source.is_dir():
        shutil.copytree(source, target)
    elif source.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, target)


def _regenerate(study: str, tmp: Path) -> Path:
    """Write ``study``'s report into ``tmp`` from copies of the committed inputs; returns the
    folder the report files are in."""
    if study == "robustness":
        _copy(RESULTS / "robustness" / "cells", tmp / "robustness" / "cells")
        _copy(
            RESULTS / "context_noise_selection" / "cells",
            tmp / "context_noise_selection" / "cells",
        )
        robustness.write_report(tmp / "robustness")
    elif study == "intersection_tables":
        _copy(RESULTS / "intersection_tables" / "cells", tmp / "intersection_tables" / "cells")
        _copy(RESULTS / intersection_tables.NOTES, tmp / intersection_tables.NOTES)
        intersection_tables.write_report(tmp / "intersection_tables")
    else:
        _copy(RESULTS / "dart_morel", tmp / "dart_morel")
        dart_morel.write_report(tmp / "dart_morel")
    return tmp


REPORTS = {
    "robustness": ("robustness.md", "robustness.csv"),
    "intersection_tables": ("intersection_tables.md", "intersection_tables.csv"),
    "dart_morel": ("dart_morel.md",),
}


@pytest.mark.parametrize("study", sorted(REPORTS))
def test_the_committed_report_is_what_the_committed_cells_give(study, tmp_path):
    folder = _regenerate(study, tmp_path)
    for name in REPORTS[study]:
        regenerated = (folder / name).read_text()
        committed = (RESULTS / name).read_text()
        assert regenerated == committed, f"{name} differs from what its cells give: regenerate it"
