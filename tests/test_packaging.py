"""The built wheel installs into a fresh virtual environment and the README's quickstart runs
there, from a folder outside the repository.

The sdist is built from a copy of the checkout (so the checkout gets no build folders), the wheel
from the sdist (so the sdist is complete), both with the running environment's setuptools (no
download). The fresh venv gets ``torch==2.13.0`` first (from pip's cache or index: fast when the
wheel is on disk) and then the wheel with its dependencies; where pip can reach no index for
them, the test is skipped and says why.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from tests.doc_blocks import ROOT, section_blocks

pytestmark = pytest.mark.slow

UNREACHABLE = (
    "No matching distribution found",
    "Could not find a version that satisfies",
    "Failed to establish a new connection",
    "Network is unreachable",
    "Temporary failure in name resolution",
    "connection broken",
    "ProxyError",
)
"""pip's words for "no index or cache has it": a reason to skip, not a failure."""


def run(command: list[str], cwd: Path, env: dict[str, str] | None = None, check: bool = True):
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    if check and result.returncode != 0:
        raise AssertionError(
            f"{' '.join(command)} exited {result.returncode}:\n{result.stdout}\n{result.stderr}"
        )
    return result


def clean_env(**extra: str) -> dict[str, str]:
    """This process's environment without anything that would reach the checkout's code."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return {**env, "PYTHONNOUSERSITE": "1", "OMP_NUM_THREADS": "1", **extra}


@pytest.fixture(scope="module")
def dists(tmp_path_factory) -> dict[str, Path]:
    """The sdist and the wheel of the checkout as it is (tracked and untracked files that git
    does not ignore)."""
    if importlib.util.find_spec("build") is None:
        pytest.skip("needs the [dist] extra (build)")
    source = tmp_path_factory.mktemp("source")
    files = run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT
    ).stdout.split("\0")
    for name in filter(None, files):
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    out = tmp_path_factory.mktemp("dist")
    run(
        [sys.executable, "-m", "build", "--no-isolation", "--skip-dependency-check"]
        + ["--outdir", str(out), str(source)],
        cwd=source,
        env=clean_env(),
    )
    wheels, sdists = sorted(out.glob("*.whl")), sorted(out.glob("*.tar.gz"))
    assert len(wheels) == len(sdists) == 1, sorted(out.iterdir())
    return {"wheel": wheels[0], "sdist": sdists[0]}


def test_twine_check_passes(dists):
    if importlib.util.find_spec("twine") is None:
        pytest.skip("needs the [dist] extra (twine)")
    result = run([sys.executable, "-m", "twine", "check", *map(str, dists.values())], cwd=ROOT)
    assert result.stdout.count("PASSED") == 2, result.stdout


def pip_install(python: Path, *requirements: str, cwd: Path) -> None:
    """``pip install`` into the fresh venv; skip the test when no index has a requirement."""
    result = run(
        [str(python), "-m", "pip", "install", "--disable-pip-version-check", *requirements],
        cwd=cwd,
        env=clean_env(),
        check=False,
    )
    if result.returncode != 0:
        output = result.stdout + result.stderr
        if any(words in output for words in UNREACHABLE):
            tail = " | ".join(output.strip().splitlines()[-3:])
            pytest.skip(f"pip reaches no index with {' '.join(requirements)}: {tail}")
        raise AssertionError(f"pip install {' '.join(requirements)} failed:\n{output}")


def test_the_wheel_installs_in_a_fresh_venv_and_the_quickstart_runs_outside_the_repo(
    dists, tmp_path
):
    env_dir, work = tmp_path / "venv", tmp_path / "work"
    work.mkdir()
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    pip_install(python, "torch==2.13.0", cwd=work)  # first: the pinned CPU build
    pip_install(python, str(dists["wheel"]), "torch==2.13.0", cwd=work)

    probe = (
        "import importlib.metadata as m, pathlib, sb3_decil\n"
        "print(pathlib.Path(sb3_decil.__file__).parent)\n"
        "meta = m.metadata('sb3-decil')\n"
        "print(meta['Version'], meta['License'], meta['Requires-Python'])\n"
        "print(m.version('torch'))\n"
    )
    lines = run([str(python), "-c", probe], cwd=work, env=clean_env()).stdout.splitlines()
    package = Path(lines[0])
    assert env_dir in package.parents, f"sb3_decil imported from {package}, not the venv"
    assert (package / "py.typed").is_file()
    from sb3_decil.version import __version__

    assert lines[1] == f"{__version__} MIT >=3.10"
    assert lines[2].startswith("2.13.0"), lines[2]

    quickstart = section_blocks(ROOT / "README.md", "## Quickstart")[0]
    (work / "quickstart.py").write_text(quickstart.code)
    result = run([str(python), "quickstart.py"], cwd=work, env=clean_env())
    assert "DeCIL return" in result.stdout, result.stdout
    assert (work / "decil.safetensors").is_file()
