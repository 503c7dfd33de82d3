"""Sphinx configuration of the sb3-decil documentation (``make docs``)."""

from __future__ import annotations

import importlib.util
import sys
import warnings
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))  # the checkout's sb3_decil, also when it is not installed
sys.path.insert(0, str(DOCS / "_ext"))

from sb3_decil.version import __version__  # noqa: E402

# sphinx-autodoc-typehints calls an API that Sphinx 10 removes: its notice on every docstring
# is not ours to fix
warnings.filterwarnings("ignore", message=".*set_application.*", category=DeprecationWarning)

project = "sb3-decil"
author = "sb3-decil contributors"
copyright = "sb3-decil contributors"
version = release = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx_autodoc_typehints",
    "sb3_decil_docs",
]

source_suffix = {".md": "markdown"}
exclude_patterns = ["_build"]
root_doc = "index"

# MyST: ```{directive} fences, ::: fences, headings as link targets down to ###
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# autodoc: every module page lists the members defined in that module (imports re-exported by a
# package's __all__ are documented where they are defined, once), in source order
autodoc_default_options = {
    "members": True,
    "ignore-module-all": True,
    "show-inheritance": True,
    "member-order": "bysource",
}
autodoc_inherit_docstrings = False  # third-party docstrings (gymnasium's Env.step) are not ours
autosummary_generate = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
typehints_defaults = "comma"
always_document_param_types = False

# The optional extras' libraries are imported by the modules that bridge to them; where one is
# not installed its module is still documented, against a mock.
OPTIONAL_LIBRARIES = ["imitation", "highway_env", "metaworld", "minari"]
autodoc_mock_imports = [
    name for name in OPTIONAL_LIBRARIES if importlib.util.find_spec(name) is None
]

# Annotations of objects the modules import from torch and SB3 (e.g. ``PPO``) name types those
# libraries import only for type checking; they are not documented here.
suppress_warnings = ["sphinx_autodoc_typehints.forward_reference"]

html_theme = "furo"
html_title = f"sb3-decil {release}"
html_static_path = ["_static"]
html_css_files = ["custom.css"]
