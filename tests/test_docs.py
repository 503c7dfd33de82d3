"""The documentation site's examples run as written, and its API and results pages are complete.

Every ```` ```python ```` block of ``docs/**/*.md`` runs on its own, in a fresh temp folder; a
block whose fence names an extra (```` ```python extra=metaworld ````) is skipped, with the
reason shown, where that extra is not installed (the imitation blocks run in the compat job).
The ``sb3-decil`` lines of every shell block parse, and those of a ```` ```bash run ```` block
run in order. The API pages (``docs/api/*.md``) hold one ``automodule`` per public module of the
package, and the results pages include every committed report and figure of
``benchmarks/results``.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
from pathlib import Path

import pytest

import sb3_decil
from sb3_decil.cli import build_parser, main
from tests.doc_blocks import (
    EXTRAS,
    OPTIONS,
    ROOT,
    Block,
    blocks,
    cli_lines,
    exec_block,
    required_arguments,
)

DOCS = ROOT / "docs"
PAGES = sorted(path for path in DOCS.rglob("*.md") if "_build" not in path.parts)
BLOCKS = [block for page in PAGES for block in blocks(page)]
PYTHON = [block for block in BLOCKS if block.language == "python"]
SHELL = [block for block in BLOCKS if block.language in ("bash", "console", "shell")]
RESULTS = ROOT / "benchmarks" / "results"


def test_every_python_fence_is_collected_with_known_options():
    """No block is dropped silently: each ```python fence line is one collected block, and its
    options are ones the runner knows (a misspelt extra would skip a block for good)."""
    fences = sum(
        1
        for page in PAGES
        for line in page.read_text().splitlines()
        if line.startswith("```python")
    )
    assert fences == len(PYTHON) >= 20
    for block in BLOCKS:
        if block.language.startswith("{"):
            continue  # a MyST directive: its words are the directive's arguments
        assert set(block.options) <= set(OPTIONS), block.name
        assert set(block.extras) <= set(EXTRAS), f"{block.name}: extras are {sorted(EXTRAS)}"
        assert "run" not in block.options or block in SHELL, block.name


@pytest.mark.parametrize("block", PYTHON, ids=[block.name for block in PYTHON])
def test_python_example_runs(block: Block, tmp_path, monkeypatch):
    missing = block.missing_extras()
    if missing:
        pytest.skip(f"needs the [{','.join(missing)}] extra ({block.name})")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SB3_DECIL_DATA_DIR", str(tmp_path / "data"))  # MetaWorld demo cache
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    module = "docs_example_" + re.sub(r"\W", "_", block.name)
    exec_block(block, module)


def test_every_cli_line_parses():
    """A renamed or removed option fails here (optional ``[...]`` parts are left out)."""
    lines = [line for block in SHELL for line in cli_lines(block)]
    assert len(lines) >= 10
    parser = build_parser()
    for line in lines:
        assert callable(parser.parse_args(required_arguments(line)).func), line


@pytest.mark.parametrize(
    "block",
    [block for block in SHELL if "run" in block.options],
    ids=lambda block: block.name,
)
def test_cli_session_runs(block: Block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for line in cli_lines(block):
        assert "[" not in line, f"{block.name}: a run block has no optional parts: {line}"
        assert main(required_arguments(line)) == 0, line


def public_modules() -> set[str]:
    """``sb3_decil`` and every module under it without a ``_`` name part."""
    walked = pkgutil.walk_packages(sb3_decil.__path__, "sb3_decil.")
    names = {info.name for info in walked}
    return {"sb3_decil"} | {n for n in names if not any(p.startswith("_") for p in n.split("."))}


def documented_modules() -> dict[str, Path]:
    """Each module with an ``.. automodule::`` on a page of ``docs/api``, and its page."""
    found: dict[str, Path] = {}
    for page in sorted((DOCS / "api").glob("*.md")):
        for name in re.findall(r"^\.\. automodule:: (\S+)", page.read_text(), flags=re.M):
            assert name not in found, f"{name} has an automodule on {found[name]} and {page}"
            found[name] = page
    return found


def test_api_pages_cover_every_public_module():
    documented = documented_modules()
    missing = sorted(public_modules() - set(documented))
    stale = sorted(set(documented) - public_modules())
    assert not missing, (
        f"public modules without an API page entry: {missing}; add '.. automodule:: <name>' "
        "(inside an eval-rst fence) to the page of its area under docs/api/"
    )
    assert not stale, f"API pages name modules that no longer exist: {stale}"


def test_every_public_name_is_documented_where_it_is_defined():
    """autodoc documents each module's own members that have a docstring: every name of
    ``sb3_decil.__all__`` (but the version string) must be such a member of a documented
    module (the build also warns for one documented nowhere)."""
    documented = documented_modules()
    for name in sb3_decil.__all__:
        obj = getattr(sb3_decil, name)
        if name == "__version__":
            continue
        module = obj.__module__
        assert module in documented, f"sb3_decil.{name} is defined in {module}, which has no page"
        owner = importlib.import_module(module)
        assert getattr(owner, obj.__qualname__, None) is obj, f"sb3_decil.{name}"
        assert (obj.__doc__ or "").strip(), f"sb3_decil.{name} has no docstring"


def included_files() -> set[Path]:
    """Every file a docs page includes or shows as an image, resolved."""
    found = set()
    for page in PAGES:
        for target in re.findall(r"^```\{(?:include|image)\} (\S+)", page.read_text(), flags=re.M):
            found.add((page.parent / target).resolve())
    return found


def test_results_pages_include_every_report_and_figure():
    """A new report or figure under benchmarks/results gets a place on the results pages; a
    ``<study>_notes.md`` counts when its report, which embeds it, is included."""
    included = included_files()
    for path in sorted([*RESULTS.glob("*.md"), *RESULTS.glob("*.png")]):
        if path in included:
            continue
        report = RESULTS / path.name.replace("_notes.md", ".md")
        embedded = (
            path.name.endswith("_notes.md")
            and report in included
            and path.read_text().strip().splitlines()[0] in report.read_text()
        )
        assert embedded, f"{path.relative_to(ROOT)} is on no page under docs/results/"


def test_included_files_exist():
    for path in sorted(included_files()):
        assert path.is_file(), path


def test_changelog_is_on_the_site():
    assert (ROOT / "CHANGELOG.md").resolve() in included_files()


def test_the_commands_are_documented_and_exist():
    text = (DOCS / "getting-started.md").read_text()
    assert "make demo" in text and "make test" in text
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^docs:", makefile, flags=re.M) and re.search(r"^dist:", makefile, flags=re.M)
