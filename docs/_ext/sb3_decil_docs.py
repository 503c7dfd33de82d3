"""Local Sphinx extension of the sb3-decil docs.

Docstrings: the package's docstrings are written to read as plain text, and two habits of plain
text are not reStructuredText; :func:`plain_text_docstring` adapts them before napoleon runs:

- a bullet list may start right after a paragraph line and end without a blank line (blank
  lines are added around it);
- ``|x|`` is an absolute value, not a substitution (the pipes are escaped).

A private base class of a documented class (``ObservationNoise``'s ``_NoiseWrapper``) is not
documented, so the "Bases:" line names it as a literal rather than a link that cannot resolve.

A class attribute that names a module-level class of the same name (``ImitationPolicy``'s
``Hyperparameters = Hyperparameters``) is not documented again inside the class: autodoc would
repeat the whole class there (an attribute naming another class shows as "alias of").

``{sb3-public-names}``: a summary table of every name in ``sb3_decil.__all__``, each linked to
the page of the module that defines it, generated at build time from the package itself (so a
name added to or removed from ``__all__`` needs no edit here). A name whose defining module has
no ``automodule`` under ``docs/api/`` is a build warning (an error under ``-W``).
"""

from __future__ import annotations

import importlib
import inspect
import re
from typing import Any

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.application import Sphinx
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective

logger = logging.getLogger(__name__)


def canonical_name(package: str, name: str) -> str | None:
    """Where ``package.name`` is defined (``module.qualname``), or None for a plain value
    (e.g. ``__version__``) that has no definition of its own to link to."""
    obj = getattr(importlib.import_module(package), name)
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not isinstance(module, str) or not isinstance(qualname, str):
        return None
    return f"{module}.{qualname}"


class PublicNames(SphinxDirective):
    """``{sb3-public-names} <package>``: an autosummary of the package's ``__all__``."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        package = self.arguments[0]
        names = importlib.import_module(package).__all__
        rows, values = [], []
        for name in sorted(names, key=str.lower):
            target = canonical_name(package, name)
            if target is None:
                values.append(name)
            else:
                rows.append(f"   ~{target.removeprefix(package + '.')}")  # under currentmodule
                self.env.app.sb3_public_targets[target] = (self.env.docname, f"{package}.{name}")
        text = [f".. currentmodule:: {package}", "", ".. autosummary::", "   :nosignatures:"]
        text += ["", *rows, ""]
        for name in values:
            text.append(
                f"``{package}.{name}`` = ``{getattr(importlib.import_module(package), name)!r}``"
            )
            text.append("")
        container = nodes.container()
        self.state.nested_parse(StringList(text, source=self.env.docname), 0, container)
        return container.children


LIST_ITEM = re.compile(r"^(\s*)(?:[-*+]|\d+[.)])\s+\S")
ABSOLUTE_VALUE = re.compile(r"(?<![`\\])\|([A-Za-z_]\w*)\|(?!`)")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def plain_text_lists(lines: list[str]) -> list[str]:
    """``lines`` with a blank line before a list item that directly follows a paragraph line of
    its own indentation, and after a list that a line of the marker's indentation continues;
    literal blocks (after a line ending in ``::``) are left as they are."""
    out: list[str] = []
    list_indent: int | None = None  # indentation of the markers of the list being read
    literal_indent: int | None = None  # indentation of the line that opened a literal block
    for line in lines:
        blank = not line.strip()
        if literal_indent is not None and (blank or _indent(line) > literal_indent):
            out.append(line)
            continue
        literal_indent = None
        previous_blank = not out or not out[-1].strip()
        item = LIST_ITEM.match(line)
        if blank:
            pass
        elif item:
            indent = len(item.group(1))
            if not previous_blank and list_indent != indent and _indent(out[-1]) == indent:
                out.append("")
            list_indent = indent
        elif list_indent is not None and _indent(line) <= list_indent:
            if not previous_blank:
                out.append("")
            list_indent = None
        out.append(line)
        if line.rstrip().endswith("::"):
            literal_indent, list_indent = _indent(line), None
    return out


def plain_text_docstring(
    app: Sphinx, what: str, name: str, obj: Any, options: Any, lines: list[str]
) -> None:
    """``autodoc-process-docstring`` hook (before napoleon's): see the module docstring."""
    lines[:] = [ABSOLUTE_VALUE.sub(r"\\|\1\\|", line) for line in plain_text_lists(lines)]


def skip_repeated_class(
    app: Sphinx, what: str, name: str, obj: Any, skip: bool, options: Any
) -> bool | None:
    """``autodoc-skip-member`` hook: see the module docstring."""
    if what == "class" and inspect.isclass(obj) and obj.__qualname__ == name:
        return True
    return None


def private_bases_as_literals(
    app: Sphinx, name: str, obj: Any, options: Any, bases: list[Any]
) -> None:
    """``autodoc-process-bases`` hook: see the module docstring."""
    for index, base in enumerate(bases):
        if inspect.isclass(base) and base.__name__.startswith("_"):
            bases[index] = f"``{base.__module__}.{base.__qualname__}``"


def check_public_targets(app: Sphinx, env: Any) -> None:
    """Warn for each public name whose definition is documented nowhere in the site."""
    documented = env.domaindata["py"]["objects"]
    for target, (docname, public) in sorted(app.sb3_public_targets.items()):
        if target not in documented:
            logger.warning(
                "%s (defined as %s) is not documented: add an automodule of its module to a "
                "page under docs/api/",
                public,
                target,
                location=docname,
            )


def setup(app: Sphinx) -> dict[str, Any]:
    app.sb3_public_targets = {}
    app.add_directive("sb3-public-names", PublicNames)
    app.connect("env-check-consistency", check_public_targets)
    app.connect("autodoc-process-docstring", plain_text_docstring, priority=100)
    app.connect("autodoc-skip-member", skip_repeated_class)
    app.connect("autodoc-process-bases", private_bases_as_literals)
    return {"parallel_read_safe": False, "parallel_write_safe": True}
