"""Every bad invocation of the CLI: one line on stderr, exit status 2 (usage) or 1 (run time).

The table of invocations lives in ``benchmarks/hardening.py``, whose report counts them too.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from benchmarks.hardening import check_cli_case, cli_cases, cli_files, run_cli_case
from sb3_decil.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return cli_files(tmp_path_factory.mktemp("cli"))


def test_every_bad_invocation_prints_one_line_and_exits_with_its_code(files):
    cases = cli_cases(files)
    failures = {name: check_cli_case(*case) for name, case in cases.items()}
    assert not {k: v for k, v in failures.items() if v}, failures
    assert len(cases) >= 24


def test_a_good_invocation_passes_the_same_check(files):
    status, err = run_cli_case(["eval", files["policy"], "--episodes", "1"])
    assert status == 0 and err == ""


def test_debug_shows_the_traceback(files):
    out = str(Path(files["demos"]).with_name("debug.safetensors"))
    argv = ["--debug", "train", files["demos"], "--out", out, "--method", "BC"]
    with pytest.raises(ValueError, match="unknown hyperparameter"):
        main([*argv, "--kwargs", "bogus=1"])


def test_metaworld_missing_is_a_one_line_error(files, monkeypatch):
    monkeypatch.setitem(sys.modules, "metaworld", None)  # as if not installed
    argv = ["eval", files["policy"], "--env", "metaworld/drawer-close-v3", "--episodes", "1"]
    status, err = run_cli_case(argv)
    assert status in (1, 2) and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "metaworld" in err.lower()
