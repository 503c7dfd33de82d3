"""The shared runner: resuming, provenance, the process pool, variants as data."""

from __future__ import annotations

import hashlib
import importlib
import json
import re
import shlex
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
from gymnasium import spaces

from benchmarks import common
from benchmarks.common import (
    BENCHMARKS,
    RESULTS,
    Cell,
    CellsFailedError,
    DirtyCheckoutError,
    Variant,
    cell_path,
    legacy_lines,
    load_cells,
    machine_line,
    publish,
    report_dir,
    run_cells,
)

CELLS = [Cell("task-a", "BC", "standard", 0), Cell("task-b", "BC", "standard", 0)]


def git(folder: Path, *args: str) -> bytes:
    return subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
        cwd=folder, capture_output=True, check=True,
    ).stdout  # fmt: skip


@pytest.fixture
def checkout(tmp_path_factory, monkeypatch) -> Path:
    """A fresh git checkout with one committed file, as the code whose provenance cells
    record (the tests must not depend on whether the working tree they run from is clean)."""
    folder = tmp_path_factory.mktemp("checkout")
    git(folder, "init", "-q")
    (folder / "code.py").write_text("x = 1\n")
    git(folder, "add", "code.py")
    git(folder, "commit", "-q", "-m", "code")
    monkeypatch.setattr(common, "CHECKOUT", folder)
    return folder


@pytest.fixture(autouse=True)
def clean_checkout(checkout) -> Path:
    return checkout


def fake_run(cell: Cell) -> dict:
    """A cell function that trains nothing (module level: the pool pickles it by name)."""
    return {"cell": asdict(cell), "value": len(cell.task)}


def test_runner_skips_finished_cells_and_runs_missing_ones(tmp_path, capsys):
    finished = cell_path(tmp_path, CELLS[0])
    finished.write_text('{"cell": "stored earlier"}')
    calls = []

    def run(cell: Cell) -> dict:
        calls.append(cell)
        return fake_run(cell)

    run_cells(CELLS, run, tmp_path)
    assert calls == [CELLS[1]]
    assert finished.read_text() == '{"cell": "stored earlier"}'  # not rewritten
    assert json.loads(cell_path(tmp_path, CELLS[1]).read_text())["value"] == 6
    assert "2 cells, 1 done, 1 to run" in capsys.readouterr().out
    run_cells(CELLS, run, tmp_path)
    assert calls == [CELLS[1]]
    assert "2 cells, 2 done, 0 to run" in capsys.readouterr().out
    assert [cell["cell"] for cell in load_cells(tmp_path)] == ["stored earlier", asdict(CELLS[1])]


def test_new_cells_carry_provenance(tmp_path, checkout):
    import numpy
    import torch

    run_cells(CELLS[:1], fake_run, tmp_path)
    stored = json.loads(cell_path(tmp_path, CELLS[0]).read_text())
    assert stored["cell"] == asdict(CELLS[0]) and stored["value"] == 6
    assert stored["wall_seconds"] >= 0
    origin = stored["provenance"]
    assert origin["command"] == shlex.join(sys.orig_argv)  # this process's own command line
    assert origin["git_commit"] == git(checkout, "rev-parse", "HEAD").decode().strip()
    assert origin["git_dirty"] is False and "git_diff_sha256" not in origin
    assert origin["versions"]["torch"] == torch.__version__
    assert origin["versions"]["numpy"] == numpy.__version__
    assert set(origin["versions"]) == {"sb3_decil", "torch", "numpy", "gymnasium", "python"}
    assert origin["platform"] and origin["machine"]
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():  # the model name of the machine that ran the cell
        models = {line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                  if line.startswith("model name")}  # fmt: skip
        assert origin["cpu"] in models
    blas = re.search(r"BLAS_INFO=([^,\s]+)", torch.__config__.show())
    assert origin["builds"]["torch"].startswith(f"BLAS {blas[1] if blas else 'unknown'}, ")
    assert "CPU capability" in origin["builds"]["torch"]
    numpy_blas = numpy.show_config(mode="dicts")["Build Dependencies"]["blas"]
    assert origin["builds"]["numpy"].startswith(f"BLAS {numpy_blas['name']}")


def test_a_full_run_from_uncommitted_code_is_refused_unless_allowed(tmp_path, checkout, capsys):
    calls = []
    (checkout / "code.py").write_text("x = 2\n")  # uncommitted: the commit is not this code
    out = tmp_path / "refused"
    with pytest.raises(SystemExit) as stop:
        _study(tmp_path, ["run", "--out", str(out)], calls)
    assert stop.value.code == 2 and "uncommitted changes" in capsys.readouterr().err
    assert calls == [] and not list(out.rglob("*.json"))  # refused before any cell
    with pytest.raises(DirtyCheckoutError, match="--allow-dirty"):
        run_cells(CELLS, fake_run, out)  # the runner itself, without the command line
    assert not list(out.rglob("*.json"))

    allowed = tmp_path / "allowed"
    _study(tmp_path, ["run", "--allow-dirty", "--out", str(allowed)], calls)
    origin = load_cells(allowed / "cells")[0]["provenance"]
    diff = git(checkout, "diff", "HEAD", "--binary")
    assert origin["git_dirty"] is True
    assert origin["git_diff_sha256"] == hashlib.sha256(diff).hexdigest()
    # a new file counts as a change too, and changes the hash
    (checkout / "new.py").write_text("y = 3\n")
    run_cells(CELLS[1:], fake_run, allowed / "cells", allow_dirty=True)
    second = json.loads(cell_path(allowed / "cells", CELLS[1]).read_text())["provenance"]
    expected = hashlib.sha256(diff + b"new.py\0y = 3\n").hexdigest()
    assert second["git_diff_sha256"] == expected != origin["git_diff_sha256"]
    # smoke cells never reach the committed folders: --quick may run from any code
    _study(tmp_path, ["run", "--quick", "--out", str(tmp_path / "smoke")], calls)
    assert load_cells(tmp_path / "smoke" / "cells")[0]["provenance"]["git_dirty"] is True


STUDIES = (
    "ablation", "budget", "context_noise_selection", "dart_morel", "filter_candidates",
    "highway_intersection", "intersection_tables", "metaworld_noise", "oracle_protocol",
    "robustness", "sensitivity",
)  # fmt: skip
"""Every study that stores cells (``sensitivity`` has no ``run`` subcommand)."""


@pytest.mark.parametrize("study", STUDIES)
def test_every_study_run_takes_allow_dirty(study, monkeypatch, capsys):
    module = importlib.import_module(f"benchmarks.{study}")
    command = ["--help"] if study == "sensitivity" else ["run", "--help"]
    monkeypatch.setattr(sys, "argv", [study, *command])
    with pytest.raises(SystemExit) as stop:
        module.main()
    assert stop.value.code == 0 and "--allow-dirty" in capsys.readouterr().out


def test_reports_mark_their_legacy_cells():
    with_origin = {"cell": asdict(CELLS[0]), "provenance": {"git_commit": "abc"}}
    legacy = {"cell": asdict(CELLS[1])}
    assert legacy_lines([with_origin]) == []
    assert "all 1 cells of this report" in legacy_lines([legacy])[0]
    note = legacy_lines([with_origin, legacy])[0]
    assert note.startswith("**Legacy cells**: 1 of 2 cells (`task-b__BC__standard__s0`)")
    # the committed reports whose cells have no provenance say so
    reports = {"sensitivity": "sensitivity_ratio.md"}
    for folder in sorted(p for p in RESULTS.iterdir() if p.is_dir()):
        cells = [json.loads(p.read_text()) for p in folder.rglob("*.json")]
        cells = [c for c in cells if isinstance(c, dict) and "cell" in c]
        report = (RESULTS / reports.get(folder.name, f"{folder.name}.md")).read_text()
        n_legacy = sum("provenance" not in c for c in cells)
        assert ("**Legacy cells**" in report) == (n_legacy > 0), folder.name


def test_process_pool_runs_every_missing_cell(tmp_path):
    run_cells(CELLS, fake_run, tmp_path, workers=2)
    stored = load_cells(tmp_path)
    assert [cell["cell"]["task"] for cell in stored] == ["task-a", "task-b"]
    assert all("provenance" in cell for cell in stored)


class _Recorder:
    def __init__(self, observation_space, action_space, **kwargs):
        self.kwargs = kwargs


def test_variant_builds_its_policy_from_data():
    variant = Variant(
        "X", _Recorder, {"a": 1}, task_kwargs={"task-a": {"b": 2}}, sigma_kwarg="noise_std"
    )
    box = spaces.Box(-1, 1, shape=(2,))
    policy = variant.build(Cell("task-a", "X", "standard", 0, sigma=0.5), box, box, seed=3)
    assert policy.kwargs == {"seed": 3, "a": 1, "b": 2, "noise_std": 0.5}
    with pytest.raises(KeyError):  # per-task settings exist for every task the variant runs on
        variant.build(Cell("task-b", "X", "standard", 0), box, box)
    assert Variant("Y", _Recorder).build(CELLS[0], box, box).kwargs == {}


def _without_timings(cell: dict) -> dict:
    """A stored cell without what differs between two identical runs (timings, provenance)."""
    cell = {key: value for key, value in cell.items() if key not in ("provenance", "wall_seconds")}
    for run in cell.get("runs", []):
        run.pop("train_seconds")
    return cell


@pytest.mark.slow
def test_ray_executor_stores_the_cells_of_the_local_executor(tmp_path):
    pytest.importorskip("ray")
    outputs = {}
    for executor in ("local", "ray"):
        out = tmp_path / executor / "intersection_tables"
        command = [
            sys.executable, "-m", "benchmarks.intersection_tables", "run", "--quick",
            "--methods", "Expert", "BC", "DeCIL", "--workers", "2", "--executor", executor,
            "--out", str(out),
        ]  # fmt: skip
        done = subprocess.run(
            command, cwd=BENCHMARKS.parent, capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, done.stderr[-3000:]
        outputs[executor] = [_without_timings(cell) for cell in load_cells(out / "cells")]
    assert len(outputs["ray"]) == 3
    assert outputs["ray"] == outputs["local"]


def test_ray_executor_without_ray_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(RuntimeError, match=r"pip install -e \"\.\[distributed\]\""):
        run_cells(CELLS, fake_run, tmp_path, executor="ray")
    with pytest.raises(ValueError, match="executor must be one of"):
        run_cells(CELLS, fake_run, tmp_path, executor="dask")


def test_a_cell_stored_by_another_runner_meanwhile_is_skipped(tmp_path, capsys):
    calls = []

    def run(cell: Cell) -> dict:
        calls.append(cell)
        # another runner stores the second cell while this one computes the first
        cell_path(tmp_path, CELLS[1]).write_text('{"cell": "the other runner"}')
        return fake_run(cell)

    run_cells(CELLS, run, tmp_path)
    assert calls == [CELLS[0]]
    assert cell_path(tmp_path, CELLS[1]).read_text() == '{"cell": "the other runner"}'
    assert "task-b__BC__standard__s0: stored meanwhile by another runner" in capsys.readouterr().out


def fails_on_task_a(cell: Cell) -> dict:
    """A cell function whose first cell raises (module level: the pool pickles it by name)."""
    if cell.task == "task-a":
        raise FloatingPointError("the solver failed")
    return fake_run(cell)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_cell_is_reported_after_the_others_are_stored(tmp_path, capsys, workers):
    with pytest.raises(CellsFailedError, match=r"1 of 2 cells failed.*task-a__BC__standard__s0"):
        run_cells(CELLS, fails_on_task_a, tmp_path, workers=workers)
    assert not cell_path(tmp_path, CELLS[0]).exists()
    assert json.loads(cell_path(tmp_path, CELLS[1]).read_text())["value"] == 6
    out, err = capsys.readouterr()
    assert "task-a__BC__standard__s0: FAILED after" in out
    assert "FloatingPointError: the solver failed" in err
    run_cells(CELLS, fake_run, tmp_path, workers=workers)  # the rerun retries the failed cell
    assert "2 cells, 1 done, 1 to run" in capsys.readouterr().out
    assert cell_path(tmp_path, CELLS[0]).exists()


def _study(tmp_path, argv, calls):
    """run_study on a study_parser whose job records its calls and trains nothing."""
    from benchmarks.common import run_study, study_parser

    parser, _ = study_parser("fake", None, tmp_path / "committed", "smoke")

    def job(args):
        calls.append(args)
        return CELLS[:1], fake_run

    def write_report(out):
        path = out / "report.md"
        path.write_text("report")
        return path

    run_study(parser, job, write_report, argv)


def test_study_command_lines_refuse_what_would_mix_or_fail_before_any_cell(tmp_path, capsys):
    calls = []
    for argv, message in (
        (["run", "--quick"], "--quick would write into the study's committed results"),
        (["run", "--out", "/proc/no/such"], "--out /proc/no/such: cannot write there"),
        (["run", "--seeds", "0", "--out", str(tmp_path / "a")], "--seeds must be >= 1"),
    ):
        with pytest.raises(SystemExit) as stop:
            _study(tmp_path, argv, calls)
        assert stop.value.code == 2 and message in capsys.readouterr().err
    # full cells stored: a --quick run into the same folder would count them as done
    full = tmp_path / "full"
    _study(tmp_path, ["run", "--out", str(full)], calls)
    with pytest.raises(SystemExit):
        _study(tmp_path, ["run", "--quick", "--out", str(full)], calls)
    assert "holds full cells" in capsys.readouterr().err
    assert len(calls) == 1  # only the good run planned its cells


@pytest.mark.parametrize(
    "command",
    [
        ["benchmarks.oracle_protocol", "run", "--quick"],
        ["benchmarks.highway_intersection", "run", "--quick"],
        ["benchmarks.dart_morel", "run", "--quick", "--out", "benchmarks/results/dart_morel"],
        ["benchmarks.sensitivity", "--quick"],
        ["benchmarks.vector_field", "--quick"],
    ],
    ids=lambda command: command[0].split(".")[1],
)
def test_studies_with_their_own_command_line_refuse_quick_into_their_results(command):
    # a smoke run there would be taken as finished cells, or replace the committed report
    done = subprocess.run(
        [sys.executable, "-m", *command],
        cwd=BENCHMARKS.parent,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2, done.stderr[-500:]
    assert "--quick would write into the study's committed results" in done.stderr


def test_a_report_without_cells_says_so_and_writes_nothing(tmp_path, capsys):
    _study(tmp_path, ["report", "--out", str(tmp_path / "empty")], [])
    assert "no finished cells yet" in capsys.readouterr().out
    assert not (tmp_path / "empty").exists()


def test_a_reports_folder_is_results_only_for_the_default_out(tmp_path, monkeypatch):
    default = tmp_path / "study"
    monkeypatch.chdir(tmp_path)
    assert report_dir(default, default) == RESULTS
    assert report_dir("study/../study", default) == RESULTS  # however --out is spelled
    assert report_dir(tmp_path / "smoke", default) == tmp_path / "smoke"


def test_publish_prints_and_writes_the_report_with_its_machine(tmp_path, capsys):
    text = f"# speed\n\n{machine_line()}\n"
    publish(text, tmp_path / "new" / "speed.md")
    assert (tmp_path / "new" / "speed.md").read_text() == text
    printed = capsys.readouterr().out
    assert printed.startswith("# speed") and f"wrote {tmp_path / 'new' / 'speed.md'}" in printed
    assert re.match(r"Machine: `.+`, \d+ CPUs, python [\d.]+, numpy [\d.]+", machine_line())
    publish(text, None)  # print only
    assert not list((tmp_path).glob("*.md"))
