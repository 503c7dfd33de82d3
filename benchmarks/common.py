"""What the studies share: the cell and variant types, the resumable runner, the result paths.

A study is a list of cells. :func:`run_cells` trains and evaluates each cell that has no
``<cell dir>/<cell.name>.json`` yet and writes that file atomically, with the
:func:`provenance` of the run that made it, so an interrupted study resumes where it stopped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import platform
import re
import shlex
import subprocess
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BENCHMARKS = Path(__file__).resolve().parent
RESULTS = BENCHMARKS / "results"
"""Committed outputs: reports at the top, one folder of cell JSONs per resumable study."""
DATA_DIR = BENCHMARKS / "data"
"""Demo cache shared by the MetaWorld studies (not committed)."""


@dataclass(frozen=True)
class Cell:
    """One training run: ``method`` (a variant name) on ``task`` with ``normalization`` and
    ``seed``; ``sigma`` is DeCIL's noise std in a sigma sweep, else None."""

    task: str
    method: str
    normalization: str
    seed: int
    sigma: float | None = None

    @property
    def name(self) -> str:
        """File stem of the cell's JSON, e.g. ``drawer-close-v3__BC__paper__s0``."""
        sigma = "" if self.sigma is None else f"__sigma{self.sigma:g}"
        return f"{self.task}__{self.method}__{self.normalization}__s{self.seed}{sigma}"


@dataclass(frozen=True)
class Variant:
    """A method as data: its policy class, the keyword arguments it gets on every task and per
    task, and how many times the study's epoch budget it trains for.

    ``sigma_kwarg``, when set, is the keyword that receives the cell's ``sigma``.
    """

    name: str
    policy: type
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    task_kwargs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    epoch_factor: int = 1
    sigma_kwarg: str | None = None

    def build(self, cell: Cell, observation_space: Any, action_space: Any, **common: Any) -> Any:
        """The untrained policy of ``cell``; ``common`` holds the study's shared settings."""
        kwargs = {**common, **self.kwargs}
        if self.task_kwargs:  # a variant with per-task settings has them for every task it runs
            kwargs.update(self.task_kwargs[cell.task])
        if self.sigma_kwarg is not None:
            kwargs[self.sigma_kwarg] = cell.sigma
        return self.policy(observation_space, action_space, **kwargs)


def single_thread() -> None:
    """One intra-op torch thread and no warnings: the setting every timed run uses."""
    import torch

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")


CHECKOUT = BENCHMARKS.parent
"""The git checkout whose commit and changes a cell's provenance records."""
CODE_PATHS = ("--", ":(top,exclude)benchmarks/results")
"""What counts as the code: the checkout outside ``benchmarks/results`` (a study writes its
results there as it runs)."""


def _git_bytes(*args: str) -> bytes | None:
    """``git <args>``'s output in :data:`CHECKOUT` (None outside a checkout, or without git)."""
    try:
        done = subprocess.run(
            ["git", *args], cwd=CHECKOUT, capture_output=True, timeout=60, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout


def _git(*args: str) -> str | None:
    output = _git_bytes(*args)
    return None if output is None else output.decode(errors="replace").strip()


def _code_is_dirty() -> bool | None:
    """Whether the checkout has uncommitted changes outside ``benchmarks/results`` (None
    outside a checkout)."""
    status = _git("status", "--porcelain", *CODE_PATHS)
    return None if status is None else bool(status)


def diff_sha256() -> str | None:
    """sha256 of the code's uncommitted changes: ``git diff HEAD --binary`` (outside
    ``benchmarks/results``), then each untracked file's path, a NUL and its bytes, in path
    order (None outside a checkout)."""
    diff = _git_bytes("diff", "HEAD", "--binary", *CODE_PATHS)
    untracked = _git_bytes("ls-files", "--others", "--exclude-standard", "-z", *CODE_PATHS)
    if diff is None or untracked is None:
        return None
    digest = hashlib.sha256(diff)
    for name in sorted(n for n in untracked.split(b"\0") if n):
        digest.update(name + b"\0" + (CHECKOUT / name.decode()).read_bytes())
    return digest.hexdigest()


class DirtyCheckoutError(RuntimeError):
    """Cells would be stored from code with uncommitted changes, without ``--allow-dirty``."""


def refuse_dirty_checkout(allow_dirty: bool) -> None:
    """:class:`DirtyCheckoutError` when the code has uncommitted changes and ``allow_dirty``
    is False: a stored cell's commit must give back the code that computed it."""
    if not allow_dirty and _code_is_dirty():
        raise DirtyCheckoutError(
            f"the code in {CHECKOUT} has uncommitted changes (git status), so its commit would "
            "not give back what computes these cells: commit them, or pass --allow-dirty to "
            "store cells that record the sha256 of the diff (git_diff_sha256)"
        )


def clean_commit() -> str | None:
    """The checkout's git commit when its code has no uncommitted changes, else None."""
    return _git("rev-parse", "HEAD") if _code_is_dirty() is False else None


def provenance(allow_dirty: bool = False) -> dict[str, Any]:
    """Where a cell's numbers come from: the command line, the git commit (None outside a
    checkout) and whether the code had uncommitted changes (results under ``benchmarks/results``
    do not count: a study writes them as it runs) with, if it had, their :func:`diff_sha256`;
    package versions and builds, the machine and CPU. :class:`DirtyCheckoutError` for
    uncommitted changes unless ``allow_dirty``."""
    import gymnasium
    import numpy
    import torch

    import sb3_decil

    refuse_dirty_checkout(allow_dirty)
    dirty = _code_is_dirty()
    origin = {
        "command": shlex.join(sys.orig_argv),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": dirty,
        "versions": {
            "sb3_decil": sb3_decil.__version__,
            "torch": torch.__version__,
            "numpy": numpy.__version__,
            "gymnasium": gymnasium.__version__,
            "python": platform.python_version(),
        },
        "builds": {"torch": _torch_build(), "numpy": _numpy_build()},
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": _cpu_model(),
    }
    if dirty:
        origin["git_diff_sha256"] = diff_sha256()
    return origin


def _torch_build() -> str:
    """torch's kernels in one line: its BLAS, the CPU capability it dispatches to, its
    parallel backend and whether MKL and oneDNN (MKL-DNN) are in (``torch.__config__``)."""
    import torch

    config = torch.__config__.show()
    parallel = re.search(r"ATen parallel backend: (.+)", torch.__config__.parallel_info())
    blas = re.search(r"BLAS_INFO=([^,\s]+)", config)
    capability = re.search(r"CPU capability usage: (\S+)", config)
    return (
        f"BLAS {blas[1] if blas else 'unknown'}, CPU capability "
        f"{capability[1] if capability else 'unknown'}, parallel "
        f"{parallel[1].strip() if parallel else 'unknown'}, MKL "
        f"{torch.backends.mkl.is_available()}, oneDNN {torch.backends.mkldnn.is_available()}"
    )


def _numpy_build() -> str:
    """numpy's BLAS (name and version) and the SIMD extensions it found, in one line
    (``numpy.show_config(mode="dicts")``, numpy >= 1.26; "unknown" before)."""
    import numpy

    try:
        config = numpy.show_config(mode="dicts")
    except TypeError:
        return "unknown"
    blas = config.get("Build Dependencies", {}).get("blas", {})
    found = config.get("SIMD Extensions", {}).get("found", [])
    return f"BLAS {blas.get('name', 'unknown')} {blas.get('version', '')}".strip() + (
        f", SIMD {' '.join(found) or 'baseline only'}"
    )


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``): float
    rounding in training, and so a rerun's exact numbers, depend on it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def is_default_out(out: Path, default_out: Path) -> bool:
    """Whether ``--out`` is the study's default (committed) folder, however it is spelled."""
    return Path(out).resolve() == Path(default_out).resolve()


def report_dir(out: Path, default_out: Path) -> Path:
    """Where a study whose figures are many writes its report: ``benchmarks/results/`` for its
    default ``--out``, else ``out`` itself (a smoke run's report stays beside its cells)."""
    return RESULTS if is_default_out(out, default_out) else Path(out)


def machine_line() -> str:
    """``Machine: `<CPU model>`, <n> CPUs, python, numpy[, torch] versions; <platform>.``: the
    line a timing report states its machine in (torch when the study imported it)."""
    import numpy

    parts = [f"`{_cpu_model() or platform.machine()}`", f"{os.cpu_count()} CPUs"]
    parts += [f"python {platform.python_version()}", f"numpy {numpy.__version__}"]
    if "torch" in sys.modules:
        parts.append(f"torch {sys.modules['torch'].__version__}")
    return f"Machine: {', '.join(parts)}; {platform.platform()}."


def publish(text: str, out: Path | None) -> None:
    """Print a report and write it to ``out`` (folders made) unless None."""
    print(text)
    if out is None:
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")


def cell_path(cell_dir: Path, cell: Cell) -> Path:
    """Where ``cell``'s result is stored."""
    return cell_dir / f"{cell.name}.json"


def load_cells(cell_dir: Path) -> list[dict[str, Any]]:
    """The finished cells in ``cell_dir`` as stored, in file-name order."""
    return [json.loads(p.read_text()) for p in sorted(cell_dir.glob("*.json"))]


def legacy_lines(cells: Sequence[Mapping[str, Any]]) -> list[str]:
    """A report's note on its legacy cells, those stored before the runner recorded their
    provenance (no commit, versions or CPU to trace their numbers to), as Markdown lines and a
    blank line; none when every cell has its provenance."""
    legacy = [cell for cell in cells if "provenance" not in cell]
    if not legacy:
        return []
    what = (
        f"all {len(cells)} cells of this report were"
        if len(legacy) == len(cells)
        else f"{len(legacy)} of {len(cells)} cells ("
        + ", ".join(f"`{Cell(**cell['cell']).name}`" for cell in legacy)
        + ") were"
    )
    return [
        f"**Legacy cells**: {what} stored before the runner recorded provenance: no commit, "
        "package versions or CPU to trace their numbers to.",
        "",
    ]


RunCell = Callable[[Cell], dict[str, Any]]
"""Trains and evaluates one cell and returns its JSON-able result (picklable for ``workers > 1``)."""


class CellsFailedError(RuntimeError):
    """Some cells of a run raised; every other cell was stored."""


EXECUTORS = ("local", "ray")
"""Where cells run: ``local`` (this process, or a process pool of ``workers``) or ``ray`` (one
Ray task with one CPU per cell; the optional ``[distributed]`` extra)."""


def study_parser(
    module: str, description: str | None, default_out: Path, quick_help: str, seeds: bool = True
) -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """The command line that the pooled studies share, ``python -m benchmarks.<module>``:
    ``run [--seeds 3] [--workers/--executor/--address] [--quick] [--allow-dirty] [--out
    default_out]`` and ``report [--out default_out]``. Returns the parser and its ``run``
    subparser (for the study's own options); :func:`run_study` parses and runs it."""
    parser = argparse.ArgumentParser(prog=f"python -m benchmarks.{module}", description=description)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    if seeds:
        run.add_argument("--seeds", type=int, default=3)
    run.add_argument("--workers", type=int, default=1, help="processes or Ray CPUs")
    run.add_argument("--executor", choices=EXECUTORS, default="local")
    run.add_argument("--address", default=None, help="Ray cluster address, e.g. auto")
    run.add_argument("--quick", action="store_true", help=quick_help)
    add_allow_dirty(run)
    run.add_argument("--out", type=Path, default=default_out)
    sub.add_parser("report").add_argument("--out", type=Path, default=default_out)
    parser.set_defaults(default_out=default_out)
    return parser, run


def add_allow_dirty(run: argparse.ArgumentParser) -> None:
    """A study's ``run`` option ``--allow-dirty`` (:func:`study_parser` adds it; a study with
    its own parser calls this)."""
    run.add_argument(
        "--allow-dirty",
        action="store_true",
        help="store cells computed from code with uncommitted changes (each records the sha256 "
        "of the diff); --quick runs always may",
    )


def dirty_allowed(args: argparse.Namespace) -> bool:
    """Whether a study's run may store cells computed from uncommitted code: with
    ``--allow-dirty``, and always for ``--quick`` (smoke cells, which never go into the
    committed folders: :func:`refuse_quick_into_default`)."""
    return bool(getattr(args, "allow_dirty", False) or getattr(args, "quick", False))


def run_study(
    parser: argparse.ArgumentParser,
    job: Callable[[argparse.Namespace], tuple[Sequence[Cell], RunCell]],
    write_report: Callable[[Path], Path | None],
    argv: Sequence[str] | None = None,
) -> None:
    """Parse a :func:`study_parser` command line and do what it says: ``run`` computes the
    missing cells of ``job(args)`` (the cells and the function that computes one) into
    ``<out>/cells``; both ``run`` and ``report`` then write the report from the stored cells
    and print the path ``write_report`` returns. Usage errors (exit 2, before any cell runs):
    ``--seeds`` or ``--workers`` below 1, an ``--out`` that cannot be written, ``--quick``
    into the study's default (committed) folder, stored cells of the other mode (quick or
    full) in ``--out``, and a full run from uncommitted code without ``--allow-dirty``. A
    report without cells says so and writes nothing."""
    args = parser.parse_args(argv)
    if args.command == "run":
        for option in ("seeds", "workers"):
            if getattr(args, option, 1) < 1:
                parser.error(f"--{option} must be >= 1")
        check_run_target(
            parser, args.out, args.default_out, args.quick, args.out / "cells", dirty_allowed(args)
        )
        cells, run = job(args)
        run_cells(
            cells,
            run,
            args.out / "cells",
            args.workers,
            executor=args.executor,
            address=args.address,
            allow_dirty=dirty_allowed(args),
        )
    if not any((args.out / "cells").glob("*.json")):
        print(f"no finished cells yet in {args.out / 'cells'}: no report written")
        return
    try:
        written = write_report(args.out)
    except OSError as error:
        parser.error(f"--out {args.out}: cannot write the report ({error.strerror or error})")
    if written is not None:
        print(f"wrote {written}")


def refuse_quick_into_default(
    parser: argparse.ArgumentParser, out: Path, default_out: Path, quick: bool
) -> None:
    """A usage error for ``--quick`` into the study's default (committed) folder: its smoke
    cells or report would mix with, or replace, the committed ones."""
    if quick and is_default_out(out, default_out):
        parser.error(
            f"--quick would write into the study's committed results in {default_out}: pass "
            "--out, e.g. --out /tmp/<study>"
        )


def refuse_dirty_run(parser: argparse.ArgumentParser, allow_dirty: bool) -> None:
    """A usage error for a run that would store cells from uncommitted code without
    ``allow_dirty`` (:func:`refuse_dirty_checkout`)."""
    try:
        refuse_dirty_checkout(allow_dirty)
    except DirtyCheckoutError as error:
        parser.error(str(error))


def check_run_target(
    parser: argparse.ArgumentParser,
    out: Path,
    default_out: Path,
    quick: bool,
    cell_dir: Path,
    allow_dirty: bool = False,
) -> None:
    """Every study's usage errors before a ``run`` computes a cell: ``--quick`` into the
    default ``--out`` (:func:`refuse_quick_into_default`), a ``cell_dir`` that cannot be made,
    stored cells of the other mode (quick or full) in it, and uncommitted code unless
    ``allow_dirty`` (:func:`dirty_allowed`)."""
    refuse_quick_into_default(parser, out, default_out, quick)
    refuse_dirty_run(parser, allow_dirty)
    try:
        cell_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--out {out}: cannot write there ({error.strerror or error})")
    _refuse_other_mode(parser, cell_dir, quick)


def _refuse_other_mode(parser: argparse.ArgumentParser, cell_dir: Path, quick: bool) -> None:
    """A usage error if ``cell_dir`` holds a cell run in the other mode (``--quick`` or not,
    as its provenance command says): it would count as done and enter the report."""
    for path in sorted(cell_dir.glob("*.json")):
        try:
            command = json.loads(path.read_text())["provenance"]["command"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # an older or foreign file: not ours to judge
        if ("--quick" in command.split()) != quick:
            stored, asked = ("--quick", "full") if not quick else ("full", "--quick")
            parser.error(
                f"{cell_dir} holds {stored} cells ({path.name}); a {asked} run would count "
                "them as done: pass another --out"
            )


@dataclass(frozen=True)
class Finished:
    """What a worker (or a driver that computes cells itself) hands the store for one cell: its
    JSON result (with its wall seconds and provenance), or the traceback of the exception it
    raised, or neither when the cell's file appeared after the todo list was made (another
    runner on the same disk stored it)."""

    cell: Cell
    seconds: float
    text: bytes | None = None
    failure: str | None = None

    @classmethod
    def computed(
        cls, cell: Cell, result: dict[str, Any], seconds: float, origin: dict[str, Any]
    ) -> Finished:
        """A cell that ran: ``result`` with its ``wall_seconds`` and ``provenance`` added."""
        stored = {**result, "wall_seconds": seconds, "provenance": origin}
        return cls(cell, seconds, text=json.dumps(stored, indent=1).encode())


def _compute_cell(job: tuple[RunCell, Cell, dict[str, Any], Path | None]) -> Finished:
    """Run one cell unless the job's ``cell_dir`` has its file by now (Ray jobs carry no
    ``cell_dir``: a remote node's disk is not the driver's); an exception becomes a failure."""
    run, cell, origin, cell_dir = job
    if cell_dir is not None and cell_path(cell_dir, cell).exists():
        return Finished(cell, 0.0)
    single_thread()
    start = time.perf_counter()
    try:
        result = run(cell)
    except Exception:  # noqa: BLE001 - reported by the driver, the other cells go on
        return Finished(cell, time.perf_counter() - start, failure=traceback.format_exc())
    return Finished.computed(cell, result, time.perf_counter() - start, origin)


def store_finished(cell_dir: Path, finished: Finished) -> bool:
    """Write a finished cell atomically (by the driver, so remote workers need no shared disk);
    a skipped cell keeps the file another runner wrote; a failed one prints its traceback and
    stores nothing (False), so the next run retries it."""
    from sb3_decil.files import atomic_write

    name = finished.cell.name
    if finished.failure is not None:
        print(f"{name}: FAILED after {finished.seconds:.0f} s", flush=True)
        print(f"{name}: {finished.failure}", file=sys.stderr, flush=True)
        return False
    if finished.text is None:
        print(f"{name}: stored meanwhile by another runner, skipped", flush=True)
        return True
    text = finished.text
    atomic_write(cell_path(cell_dir, finished.cell), lambda handle: handle.write(text))
    print(f"{name}: {finished.seconds:.0f} s", flush=True)
    return True


def _run_on_ray(
    jobs: list[tuple[RunCell, Cell, dict[str, Any], Path | None]],
    workers: int,
    address: str | None,
) -> Iterator[Finished]:
    """Each job as a Ray task with one CPU, on a local instance of ``workers`` CPUs or on the
    cluster at ``address`` (e.g. ``"auto"``), yielded as the tasks finish."""
    from sb3_decil.errors import missing_extra

    try:
        import ray
    except ImportError as error:
        raise RuntimeError(
            "executor 'ray' needs " + missing_extra("Ray", "distributed", "ray>=2.9")
        ) from error
    env_vars = {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(BENCHMARKS.parent)}
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(
            address=address,
            num_cpus=None if address else workers,
            include_dashboard=False,
            runtime_env={"env_vars": env_vars},
            log_to_driver=False,
        )
    try:
        task = ray.remote(num_cpus=1)(_compute_cell)
        pending = [task.remote(job) for job in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started_here:
            ray.shutdown()


def run_cells(
    cells: Sequence[Cell],
    run: RunCell,
    cell_dir: Path,
    workers: int = 1,
    executor: str = "local",
    address: str | None = None,
    allow_dirty: bool = False,
) -> None:
    """Run and store every cell of ``cells`` that has no file in ``cell_dir`` yet, each with
    the :func:`provenance` of this run (:class:`DirtyCheckoutError`, before any cell runs, for
    uncommitted code unless ``allow_dirty``).

    ``executor="local"``: in this process when ``workers`` is 1, else in a pool of ``workers``
    spawned processes; ``"ray"``: as Ray tasks (a local instance of ``workers`` CPUs, or the
    cluster at ``address``). Either way the driver writes each cell as it finishes, so the
    cell files and the results are the same. A local worker skips a cell whose file another
    runner on the same disk stored after this one made its todo list, so runners over
    overlapping cells (e.g. one per ``--methods``) duplicate only cells both have started.
    A cell that raises prints its traceback and is not stored; the others go on, and then
    :class:`CellsFailedError` names the failed cells (a rerun retries them).
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    todo = [cell for cell in cells if not cell_path(cell_dir, cell).exists()]
    print(f"{len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run", flush=True)
    if not todo:
        return
    origin = provenance(allow_dirty)
    failed = [
        finished.cell.name
        for finished in _finish(todo, run, cell_dir, origin, workers, executor, address)
        if not store_finished(cell_dir, finished)
    ]
    if failed:
        raise CellsFailedError(
            f"{len(failed)} of {len(todo)} cells failed (tracebacks above; the rest are stored, "
            f"and a rerun retries only these): {', '.join(failed)}"
        )


def _finish(
    todo: list[Cell],
    run: RunCell,
    cell_dir: Path,
    origin: dict[str, Any],
    workers: int,
    executor: str,
    address: str | None,
) -> Iterator[Finished]:
    """Every cell of ``todo`` computed by ``executor``, yielded as it finishes."""
    if executor == "ray":
        jobs = [(run, cell, origin, None) for cell in todo]
        yield from _run_on_ray(jobs, workers, address)
        return
    jobs = [(run, cell, origin, cell_dir) for cell in todo]
    if workers > 1:
        os.environ.setdefault("OMP_NUM_THREADS", "1")  # inherited by the spawned workers
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            yield from pool.imap_unordered(_compute_cell, jobs)
    else:
        yield from map(_compute_cell, jobs)
