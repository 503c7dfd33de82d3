"""The README's quickstart runs exactly as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _quickstart() -> str:
    text = README.read_text()
    section = text.split("## Quickstart", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, flags=re.S)
    assert match, "README has no python block under '## Quickstart'"
    return match.group(1)


def test_quickstart_is_short():
    assert len(_quickstart().strip().splitlines()) <= 20


@pytest.mark.slow
def test_quickstart_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(_quickstart(), "README quickstart", "exec"), {"__name__": "__readme__"})
    assert (tmp_path / "decil.safetensors").is_file()
    printed = capsys.readouterr().out
    mean = float(re.search(r"DeCIL return (-?[\d.]+)", printed).group(1))
    assert mean > 10.0, printed  # the expert scores ~15, a policy that does not move ~ -0.5


def test_two_commands_are_the_make_targets():
    text = README.read_text()
    makefile = (README.parent / "Makefile").read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    assert "make demo" in text and "make test" in text
    assert re.search(r"^demo:", makefile, flags=re.M) and re.search(r"^test:", makefile, flags=re.M)
    assert "torch==2.13.0" in makefile
    assert "make test" in ci
