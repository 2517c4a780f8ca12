"""The package's import graph has no cycle, counting every import Python can run.

Edges come from ``ast``: top-level imports, imports inside functions (lazy ones), imports
inside ``if TYPE_CHECKING:`` blocks and ``importlib.import_module("...")`` with a constant
name all count.  ``from protocolscope.x import y`` is an edge to ``protocolscope.x.y``
when ``y`` is a submodule, else to ``protocolscope.x``.  Importing a module of a
subpackage runs that subpackage's ``__init__`` first, so ``import protocolscope.games.base``
from outside ``protocolscope.games`` is also an edge to ``protocolscope.games``; from
inside it, the ``__init__`` is already running and adds no edge.  The root package's
``__init__`` re-exports the package, so any module importing ``protocolscope`` itself
closes a cycle: modules import the submodules they need.
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

import pytest

import protocolscope

PACKAGE = Path(protocolscope.__file__).parent


def module_names(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under package directory ``root``."""
    names = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """``name`` or its longest prefix that is a module of the package; None if outside it."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def imported_names(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Every name ``module`` imports anywhere in its file (resolved, not filtered)."""
    is_package = path.name == "__init__.py"
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = module.split(".")
                anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                names.add(sub if sub in modules else base)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value)
    return names


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the modules of the package it imports (see the module docstring)."""
    modules = module_names(root)
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        edges = set()
        for name in imported_names(module, path, modules):
            target = _known(name, modules)
            if target is None:
                continue
            edges.add(target)
            parts = target.split(".")
            for i in range(2, len(parts)):  # the subpackages whose __init__ runs first
                package = ".".join(parts[:i])
                if package in modules and not (module + ".").startswith(package + "."):
                    edges.add(package)
        edges.discard(module)
        graph[module] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or ``[]`` if it has none."""
    state: dict[str, int] = {}  # 1 on the current path, 2 finished
    path: list[str] = []

    def visit(node: str) -> list[str]:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        state[node] = 2
        path.pop()
        return []

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return []


def test_the_package_has_no_import_cycle() -> None:
    cycle = find_cycle(import_graph(PACKAGE))
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_every_module_is_in_the_graph() -> None:
    graph = import_graph(PACKAGE)
    assert {"protocolscope", "protocolscope.games", "protocolscope.analysis",
            "protocolscope.checkpoint", "protocolscope.analysis.causal"} <= set(graph)
    assert "protocolscope.checkpoint" in graph["protocolscope"]


def _write(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "pkg"


def test_the_graph_counts_lazy_type_checking_and_package_imports(tmp_path: Path) -> None:
    pkg = _write(tmp_path, {
        "pkg/__init__.py": "from pkg.a import A\n",
        "pkg/a.py": "import typing\nif typing.TYPE_CHECKING:\n    from pkg.b import B\n",
        "pkg/b.py": "def f():\n    from pkg import c\n",
        "pkg/c.py": "import importlib\nimportlib.import_module('pkg.sub.d')\n",
        "pkg/sub/__init__.py": "from . import d\n",
        "pkg/sub/d.py": "from .. import e\nimport os\n",
        "pkg/e.py": "import pkg\n",
    })
    graph = import_graph(pkg)
    assert graph == {
        "pkg": {"pkg.a"}, "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.c"},
        "pkg.c": {"pkg.sub.d", "pkg.sub"}, "pkg.sub": {"pkg.sub.d"}, "pkg.sub.d": {"pkg.e"},
        "pkg.e": {"pkg"},
    }
    assert find_cycle(graph) == ["pkg", "pkg.a", "pkg.b", "pkg.c", "pkg.sub", "pkg.sub.d",
                                 "pkg.e", "pkg"]
    graph["pkg.e"] = set()
    assert find_cycle(graph) == []


def test_a_submodule_import_inside_its_own_package_adds_no_init_edge(tmp_path: Path) -> None:
    pkg = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/sub/__init__.py": "from pkg.sub.x import X\n",
        "pkg/sub/x.py": "from pkg.sub.y import Y\n",
        "pkg/sub/y.py": "",
        "pkg/z.py": "from pkg.sub.y import Y\n",
    })
    graph = import_graph(pkg)
    assert graph["pkg.sub.x"] == {"pkg.sub.y"}
    assert graph["pkg.z"] == {"pkg.sub.y", "pkg.sub"}
    assert find_cycle(graph) == []


# --- analysis is a layer on two contracts (issue 29) ----------------------------------------

#: the record (``episodes``), the policy contract (``policy``) and the one play loop that
#: plays a policy (``play``), and the leaf utilities they use
CONTRACTS = {"protocolscope.episodes", "protocolscope.policy", "protocolscope.play"}
UTILITIES = {"protocolscope.errors", "protocolscope.storage", "protocolscope.version"}
#: the layer above analysis: what reads run directories and checkpoints (``reports``)
REPORTS = "protocolscope.reports"
_STDLIB = set(sys.stdlib_module_names) | {"__future__"}


def _third_party(path: Path, top_level_only: bool = False) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module.split(".")[0])
    return names - _STDLIB - {"protocolscope"}


def test_analysis_imports_only_the_record_the_policy_contract_and_its_siblings() -> None:
    graph = import_graph(PACKAGE)
    reach = {}
    for module, edges in graph.items():
        if module.startswith("protocolscope.analysis"):
            outside = {e for e in edges if not e.startswith("protocolscope.analysis")}
            if outside - CONTRACTS - UTILITIES:
                reach[module] = outside - CONTRACTS - UTILITIES
    assert reach == {}


def test_reports_sit_above_analysis_and_nothing_below_imports_them() -> None:
    graph = import_graph(PACKAGE)
    reports = {m for m in graph if m.startswith(REPORTS)}
    assert {"protocolscope.reports.analyze", "protocolscope.reports.html_report",
            "protocolscope.reports.runs"} <= reports
    for module, edges in graph.items():
        if module not in reports and module != "protocolscope.cli":
            assert not edges & reports, f"{module} imports {sorted(edges & reports)}"


def test_the_record_is_data_only() -> None:
    """``episodes`` imports numpy and the leaf utilities, nothing of the trainer or the
    games (its deprecated aliases resolve lazily through ``MOVED``, a table of names)."""
    graph = import_graph(PACKAGE)
    assert graph["protocolscope.episodes"] <= UTILITIES
    assert _third_party(PACKAGE / "episodes.py") == {"numpy"}
    for utility in UTILITIES:
        assert graph[utility] <= {"protocolscope.errors"}
        assert not _third_party(PACKAGE / f"{utility.split('.')[-1]}.py", top_level_only=True)


def test_the_old_import_paths_still_work() -> None:
    import protocolscope.analysis as analysis
    import protocolscope.analysis.analyze as analyze
    import protocolscope.analysis.codes as codes
    import protocolscope.analysis.compare as compare
    import protocolscope.analysis.html_report as html_report
    import protocolscope.analysis.plugin as plugin
    import protocolscope.analysis.report as report
    import protocolscope.analysis.timeline as timeline
    import protocolscope.episodes as episodes
    import protocolscope.games.base as base
    from protocolscope import games, play
    from protocolscope.games import describe

    for module in (episodes, base, plugin, analysis, analyze, codes, compare, html_report,
                   report, timeline):
        for name, where in module.MOVED.items():
            with pytest.warns(DeprecationWarning, match=f"moved to {where}"):
                found = getattr(module, name)
            assert found is getattr(importlib.import_module(where), name)
    assert episodes.MOVED == {"sample_episodes": "protocolscope.play",
                              "load_episodes": "protocolscope.play",
                              "registered_game": "protocolscope.games",
                              "routing_from_heard": "protocolscope.games.describe",
                              "describe_game": "protocolscope.games.describe"}
    assert base.MOVED == {"random_policy_reward": "protocolscope.play"}
    assert play.sample_episodes and games.registered_game and describe.derived_views
    from protocolscope.evaluate import check_rollout_request  # noqa: F401
