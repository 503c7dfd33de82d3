"""Fenced code blocks of Markdown files (the docs' pages, the README), for the tests that run them.

A fence's info string is its language and then options, e.g. ```` ```python extra=metaworld ````
(the block needs the ``[metaworld]`` extra) or ```` ```bash run ```` (its ``sb3-decil`` lines
are run, not only parsed). MyST and GitHub read the first word as the language and ignore the
rest, so the options change nothing in the rendered page.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

EXTRAS = {
    "export": "onnxruntime",
    "highway": "highway_env",
    "imitation": "imitation",
    "metaworld": "metaworld",
    "minari": "minari",
}
"""The optional extras a block may need (``extra=NAME``), each with the module it provides."""

OPTIONS = ("extra", "run")
"""The fence options a block may have."""

FENCE = re.compile(r"^(`{3,}|~{3,})(.*)$")


@dataclass(frozen=True)
class Block:
    """One fenced block: its file, the line of its opening fence, language, options and code."""

    path: Path
    line: int
    language: str
    code: str
    options: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """``<file relative to the repository>:<line>``, e.g. ``docs/guide/cli.md:12``."""
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    @property
    def extras(self) -> list[str]:
        """The extras named by ``extra=a,b``."""
        value = self.options.get("extra", "")
        return [name for name in value.split(",") if name]

    def missing_extras(self) -> list[str]:
        """The extras this block needs whose module is not installed here."""
        return [name for name in self.extras if importlib.util.find_spec(EXTRAS[name]) is None]


def blocks(path: Path) -> Iterator[Block]:
    """Every fenced block of a Markdown file, in order (a fence closes on a line of the same
    characters, at least as many; an unclosed fence is a ``ValueError``)."""
    lines = path.read_text().splitlines()
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if match is None:
            i += 1
            continue
        fence, info = match.group(1), match.group(2).split()
        start = i
        i += 1
        body = []
        while i < len(lines) and not (
            lines[i].startswith(fence[0] * len(fence)) and not lines[i].strip(fence[0]).strip()
        ):
            body.append(lines[i])
            i += 1
        if i == len(lines):
            raise ValueError(f"{path}:{start + 1}: unclosed code fence")
        i += 1
        options = {}
        for word in info[1:]:
            key, _, value = word.partition("=")
            options[key] = value
        yield Block(path, start + 1, info[0] if info else "", "\n".join(body) + "\n", options)


def section_blocks(path: Path, heading: str, language: str = "python") -> list[Block]:
    """The blocks of ``language`` under the Markdown heading ``heading`` (e.g.
    ``"## Quickstart"``), up to the next heading of the same level or higher."""
    level = len(heading) - len(heading.lstrip("#"))
    lines = path.read_text().splitlines()
    start = next((i for i, line in enumerate(lines, 1) if line.strip() == heading), None)
    if start is None:
        raise ValueError(f"{path} has no heading {heading!r}")
    end = next(
        (
            i
            for i, line in enumerate(lines, 1)
            if i > start and re.match(rf"^#{{1,{level}}} ", line) and not _inside_fence(lines, i)
        ),
        len(lines) + 1,
    )
    return [b for b in blocks(path) if start < b.line < end and b.language == language]


def _inside_fence(lines: list[str], number: int) -> bool:
    """Whether 1-based line ``number`` lies inside a fenced block (an odd number of fences
    before it)."""
    return sum(1 for line in lines[: number - 1] if FENCE.match(line)) % 2 == 1


def exec_block(block: Block, module_name: str) -> dict[str, Any]:
    """Run a Python block as the body of a fresh module ``module_name`` (so that dataclasses and
    ``f"{__name__}:Class"`` entry points find it in ``sys.modules``); the module is removed
    again afterwards. Returns its namespace."""
    module = types.ModuleType(module_name)
    sys.modules[module_name] = module
    try:
        exec(compile(block.code, block.name, "exec"), module.__dict__)
    finally:
        del sys.modules[module_name]
    return module.__dict__


def cli_lines(block: Block) -> list[str]:
    """The ``sb3-decil`` command lines of a shell block, comments stripped."""
    return [
        line.split("  #", 1)[0].strip()
        for line in block.code.splitlines()
        if line.startswith("sb3-decil ")
    ]


def required_arguments(line: str) -> list[str]:
    """A synopsis line's arguments without its optional ``[...]`` parts and the program name."""
    return shlex.split(re.sub(r"\[[^\]]*\]", "", line))[1:]
