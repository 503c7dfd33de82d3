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

# Nitpicky: every cross-reference must resolve (``make docs`` runs with -W). The targets below
# live in other projects' documentation; there are no intersphinx inventories offline, so
# references to them cannot be checked and are ignored, one package each. sb3_decil's own names
# are never ignored.
nitpicky = True
nitpick_ignore_regex = [
    (r"py:.*", r"numpy(\..*)?"),  # numpy: no inventory offline
    (r"py:.*", r"torch(\..*)?"),  # torch: no inventory offline
    (r"py:.*", r"typing(\..*)?"),  # stdlib typing: no inventory offline
    (r"py:.*", r"collections(\..*)?"),  # stdlib collections.abc: no inventory offline
    (r"py:.*", r"Ellipsis"),  # the builtin ``...`` of tuple[int, ...]: no inventory offline
    (r"py:.*", r"gymnasium(\..*)?"),  # gymnasium: no inventory offline
    (r"py:.*", r"stable_baselines3(\..*)?"),  # Stable-Baselines3: no inventory offline
    (r"py:.*", r"pathlib(\..*)?"),  # stdlib pathlib: no inventory offline
    (r"py:.*", r"os(\..*)?"),  # stdlib os (os.PathLike): no inventory offline
    (r"py:.*", r"io(\..*)?"),  # stdlib io: no inventory offline
    (r"py:.*", r"argparse(\..*)?"),  # stdlib argparse: no inventory offline
    (r"py:.*", r"highway_env(\..*)?"),  # highway-env: no inventory offline
    (r"py:.*", r"imitation(\..*)?"),  # imitation: no inventory offline
    (r"py:.*", r"onnxruntime(\..*)?"),  # onnxruntime: no inventory offline
    (r"py:.*", r"onnx(\..*)?"),  # onnx: no inventory offline
    (r"py:.*", r"metaworld(\..*)?"),  # Meta-World: no inventory offline
    (r"py:.*", r"minari(\..*)?"),  # Minari: no inventory offline
]
# The training loop's TypeVars, which the annotations of its Batch protocol and LossFunction
# alias name: autodoc documents no TypeVar, and a page entry for each would say nothing.
nitpick_ignore = [
    ("py:obj", "sb3_decil.training.BatchT"),
    ("py:obj", "sb3_decil.training.BatchT_co"),
]
