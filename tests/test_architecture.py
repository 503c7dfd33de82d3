"""Structure of the package: no runtime import cycle, no private name shared between modules, no
study cited by the library, a top-level namespace that is what ``__all__`` says, and an
``import sb3_decil`` that leaves other libraries' classes alone.

The checkers read source files (``ast``), so each is first shown to catch what it looks for on a
small synthetic package or snippet.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.policies import BasePolicy

import sb3_decil
from sb3_decil import Demos, IntersectionExpert
from sb3_decil.envs import INTERSECTION_ID
from sb3_decil.envs.experts import ScriptedExpert

PACKAGE = Path(sb3_decil.__file__).parent
ROOT = PACKAGE.parent


# ---------------------------------------------------------------------- the import graph
def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``package`` under ``root`` (a
    package's name is its ``__init__.py``)."""
    modules = {}
    for path in (root / package).rglob("*.py"):
        parts = path.relative_to(root).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def runtime_imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement anywhere in ``tree`` (module level, in functions, in classes),
    except those under ``if TYPE_CHECKING:``, which never run."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _parents(name: str) -> list[str]:
    """``"a.b.c"`` -> ``["a", "a.b"]``: the packages Python initializes before ``a.b.c``."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The module a ``from ... import`` names, with relative imports resolved."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Module -> the package modules it runs on import or later (function-level imports too).

    ``import a.b`` and ``from a.b import x`` run ``a.b`` and the packages above it (whose
    ``__init__`` runs first, with everything it re-exports); ``from a import b`` runs ``a``'s
    ``__init__`` (``from sb3_decil import z`` depends on the whole top-level namespace) and
    ``a.b`` when that is a submodule. Packages above the importer itself are already being
    initialized when it runs, so they count only where named explicitly.
    """
    modules = module_files(root, package)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        own_parents = set(_parents(name))
        targets: set[str] = set()
        for node in runtime_imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                named = [alias.name for alias in node.names]
            else:
                source = _absolute(node, name, is_package)
                named = [source] + [f"{source}.{alias.name}" for alias in node.names]
            for target in named:
                implied = [p for p in _parents(target) if p not in own_parents]
                targets.update(t for t in [*implied, target] if t in modules and t != name)
        graph[name] = targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None."""
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == "open":
                return stack[stack.index(target) :] + [target]
            if target not in state and (cycle := visit(target)):
                return cycle
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def write_package(root: Path, files: dict[str, str]) -> None:
    for relative, text in files.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_graph_counts_imports_inside_functions(tmp_path):
    write_package(
        tmp_path,
        {
            "fn/__init__.py": "",
            "fn/a.py": "from fn.b import g\n",
            "fn/b.py": """
                from typing import TYPE_CHECKING

                if TYPE_CHECKING:
                    from fn.c import C  # never runs: not an edge


                def g():
                    from fn.a import f

                    return f
            """,
            "fn/c.py": "import fn.b\n",
        },
    )
    graph = import_graph(tmp_path, "fn")
    assert graph["fn.b"] == {"fn.a"}
    assert find_cycle(graph) == ["fn.a", "fn.b", "fn.a"]


def test_the_graph_counts_package_re_exports(tmp_path):
    write_package(
        tmp_path,
        {
            # from top import Model: needs top/__init__, which imports models, which imports util
            "top/__init__.py": "from top.models import Model\n",
            "top/models.py": "from top.util import helper\n\nModel = helper\n",
            "top/util.py": "def helper():\n    from top import Model\n\n    return Model\n",
        },
    )
    assert find_cycle(import_graph(tmp_path, "top")) == ["top", "top.models", "top.util", "top"]
    write_package(
        tmp_path,
        {
            # from sub.leaf import VALUE runs sub/__init__, which re-exports heavy, which needs user
            "pkg/__init__.py": "",
            "pkg/sub/__init__.py": "from pkg.sub.heavy import Heavy\n",
            "pkg/sub/heavy.py": "from pkg.user import use\n\nHeavy = use\n",
            "pkg/sub/leaf.py": "VALUE = 1\n",
            "pkg/user.py": "from pkg.sub.leaf import VALUE\n\n\ndef use():\n    return VALUE\n",
        },
    )
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.user"] == {"pkg.sub", "pkg.sub.leaf"}
    assert find_cycle(graph) == ["pkg.sub", "pkg.sub.heavy", "pkg.user", "pkg.sub"]
    assert graph["pkg.sub.heavy"] == {"pkg.user"}  # its own package is not an edge


def test_no_runtime_import_cycle_between_sb3_decil_modules():
    graph = import_graph(ROOT, "sb3_decil")
    assert "sb3_decil.data.demos" in graph["sb3_decil.policies.base"]
    assert "sb3_decil.integrations.minari" in graph["sb3_decil.data.demos"]  # in from_minari
    assert find_cycle(graph) is None


# ---------------------------------------------------------------------- private names
def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(source: str, module: str, modules: set[str]) -> list[tuple[int, str]]:
    """``(line, what)`` for each private name of another package module that ``source`` (the
    text of ``module``) imports (``from sb3_decil.x import _y``) or reads as an attribute of an
    imported module (``x._y``, ``sb3_decil.x._y``)."""
    package = module.split(".")[0]
    tree = ast.parse(source)
    found = []
    bound: dict[str, str] = {}  # local name -> the package module it is
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == package:
            for alias in node.names:
                if node.module != module and _is_private(alias.name):
                    found.append((node.lineno, f"from {node.module} import {alias.name}"))
                if f"{node.module}.{alias.name}" in modules:
                    bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == package:
                    local = alias.asname or alias.name.split(".")[0]
                    bound[local] = alias.name if alias.asname else package
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
            continue
        chain, value = [], node.value
        while isinstance(value, ast.Attribute):
            chain.append(value.attr)
            value = value.value
        if isinstance(value, ast.Name) and value.id in bound:
            owner = ".".join([bound[value.id], *reversed(chain)])
            if owner in modules and owner != module:
                found.append((node.lineno, f"{owner}.{node.attr}"))
    return sorted(found)


def test_the_private_name_check_catches_imports_and_module_attributes():
    snippet = """
        import sb3_decil
        import sb3_decil.checkpoint as ck
        from sb3_decil import checkpoint
        from sb3_decil.errors import _hidden, is_int
        from sb3_decil.here import _mine


        def f(self):
            checkpoint._short(1)
            ck._short(2)
            sb3_decil.checkpoint._short(3)
            self._fine, is_int._fine, checkpoint.__name__, _mine
    """
    modules = {"sb3_decil", "sb3_decil.checkpoint", "sb3_decil.errors", "sb3_decil.here"}
    assert private_uses(textwrap.dedent(snippet), "sb3_decil.here", modules) == [
        (5, "from sb3_decil.errors import _hidden"),
        (10, "sb3_decil.checkpoint._short"),
        (11, "sb3_decil.checkpoint._short"),
        (12, "sb3_decil.checkpoint._short"),
    ]


def test_no_private_name_is_used_across_sb3_decil_modules():
    modules = module_files(ROOT, "sb3_decil")
    found = {
        f"{path.relative_to(ROOT)}:{line}": what
        for name, path in modules.items()
        for line, what in private_uses(path.read_text(), name, set(modules))
    }
    assert found == {}


# ---------------------------------------------------------------------- no studies in the library
BENCHMARK_REFERENCE = re.compile(r"\bbenchmarks[/.]\w")
"""A path under ``benchmarks/`` (results files) or a ``benchmarks.<study>`` module."""


def benchmark_citations(source: str) -> list[int]:
    """Lines of ``source`` that cite ``benchmarks/...`` or ``benchmarks.<module>``."""
    return [
        number
        for number, line in enumerate(source.splitlines(), start=1)
        if BENCHMARK_REFERENCE.search(line)
    ]


def test_the_benchmark_citation_check_catches_results_files_and_study_modules():
    snippet = """\
        \"\"\"Default 0.2 (``benchmarks/results/defaults.md``).\"\"\"
        from benchmarks.common import publish
        HELP = "run python -m benchmarks.speed"
        NOTE = "defaults are documented, not benchmarks."
        PATH = "my_benchmarks/x"
    """
    assert benchmark_citations(textwrap.dedent(snippet)) == [1, 2, 3]


def test_no_library_file_cites_the_benchmarks():
    cited = {
        f"{path.relative_to(ROOT)}:{line}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for line in benchmark_citations(path.read_text())
    }
    assert cited == set()


# ---------------------------------------------------------------------- the public namespace
def _namespace(module_name: str) -> tuple[dict[str, str], set[str], set[str]]:
    """From the top level of ``module_name``'s file: (public name -> the module it is imported
    from, the public names it defines, the names it calls on import)."""
    tree = ast.parse(Path(importlib.import_module(module_name).__file__).read_text())
    imported = {
        alias.asname or alias.name: node.module
        for node in tree.body
        if isinstance(node, ast.ImportFrom) and node.module != "__future__"
        for alias in node.names
        if not _is_private(alias.asname or alias.name)
    }
    defined = {
        node.name
        for node in tree.body
        if isinstance(node, ast.FunctionDef | ast.ClassDef) and not node.name.startswith("__")
    } | {
        target.id
        for node in tree.body
        if isinstance(node, ast.Assign | ast.AnnAssign)
        for target in (node.targets if isinstance(node, ast.Assign) else [node.target])
        if isinstance(target, ast.Name) and target.id != "__all__"
    }
    called = {
        node.value.func.id
        for node in tree.body
        if isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Call)
        and isinstance(node.value.func, ast.Name)
    }
    return imported, {n for n in defined if not _is_private(n)}, called


PURE_REEXPORTS = (
    "sb3_decil",
    "sb3_decil._api",
    "sb3_decil.algorithms",
    "sb3_decil.data",
    "sb3_decil.policies",
)
"""Packages whose ``__init__`` only gathers names from their modules (module-level dunders such
as a PEP 562 ``__getattr__`` aside)."""
LAZY_REEXPORTS = {"sb3_decil": "sb3_decil._api"}
"""Packages that gather the rest of their names on first use from the module named."""


@pytest.mark.parametrize("package", [*PURE_REEXPORTS, "sb3_decil.envs"])
def test_all_names_each_export_once_as_the_module_it_comes_from_defines_it(package):
    module = importlib.import_module(package)
    names = module.__all__
    assert len(names) == len(set(names)), sorted(n for n in set(names) if names.count(n) > 1)
    imported, defined, called = _namespace(package)
    if package in LAZY_REEXPORTS:
        lazy, _, _ = _namespace(LAZY_REEXPORTS[package])
        assert not set(lazy) & set(imported)
        imported.update(lazy)
    assert set(names) <= set(imported) | defined
    if package in PURE_REEXPORTS:  # every public import is exported (not what runs on import)
        assert not defined and set(names) == set(imported) - called
    for name in names:
        value = getattr(module, name)
        if name in imported:
            assert getattr(importlib.import_module(imported[name]), name) is value, name
        if isinstance(value, type) or inspect.isfunction(value):
            home = importlib.import_module(value.__module__)
            assert value.__module__.startswith("sb3_decil.") and getattr(home, name) is value


def test_import_sb3_decil_loads_the_policies_on_first_use_only():
    code = """
        import sys
        import sb3_decil
        loaded = "sb3_decil.policies" in sys.modules
        from sb3_decil import BC, DART, load_policy
        print(loaded, BC.__module__, "sb3_decil.algorithms" in sys.modules, "BC" in dir(sb3_decil))
    """
    result = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, check=True
    )
    assert result.stdout.split() == ["False", "sb3_decil.policies.bc", "True", "True"]
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        sb3_decil.nothing  # noqa: B018


# ---------------------------------------------------------------------- other libraries untouched
def test_importing_sb3_decil_registers_no_virtual_subclass():
    code = """
        import abc

        registered = []
        register = abc.ABCMeta.register
        abc.ABCMeta.register = lambda cls, sub: registered.append(sub) or register(cls, sub)
        import sb3_decil  # noqa: E402
        print([s.__qualname__ for s in registered if s.__module__.startswith("sb3_decil")])
    """
    result = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "[]"


def test_scripted_experts_really_are_sb3_policies_and_rollouts_take_them():
    assert BasePolicy in ScriptedExpert.__mro__ and BasePolicy in IntersectionExpert.__mro__
    expert = IntersectionExpert(seed=0)
    assert isinstance(expert, BasePolicy) and list(expert.parameters()) == []
    observations = np.zeros((3, 4), np.float32)
    actions, state = expert.predict(observations, deterministic=True)  # imitation's call
    assert actions.shape == (3, 2) and state is None and expert(observations[0]).shape == (2,)
    demos = Demos.collect(INTERSECTION_ID, IntersectionExpert(), n_episodes=2, seed=0)
    assert demos.n_episodes == 2
    venv = make_vec_env(INTERSECTION_ID, n_envs=2, seed=0)
    returns, _ = evaluate_policy(expert, venv, n_eval_episodes=2, return_episode_rewards=True)
    assert len(returns) == 2


def test_imitation_rollouts_take_the_expert_as_it_is():
    rollout = pytest.importorskip("imitation.data.rollout")
    from imitation.data.wrappers import RolloutInfoWrapper
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: RolloutInfoWrapper(gym.make(INTERSECTION_ID))])
    trajectories = rollout.rollout(
        IntersectionExpert(seed=0),
        venv,
        rollout.make_sample_until(min_episodes=2),
        rng=np.random.default_rng(0),
    )
    assert len(trajectories) >= 2 and len(Demos.from_imitation(trajectories)) > 0
