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
import sys
from pathlib import Path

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
            "protocolscope.runs.checkpoint", "protocolscope.analysis.causal"} <= set(graph)
    assert graph["protocolscope"] == {"protocolscope.errors", "protocolscope.version"}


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


# --- the layers are folders (issue 39) ------------------------------------------------------

#: each layer of the package, lowest first: a module may import its own layer and the layers
#: before it, never one after it (the leaf utilities come first; ``runs.storage`` is one of
#: them: the record writes through it)
LAYERS = (
    ("utilities", ("protocolscope.errors", "protocolscope.version", "protocolscope.streams",
                   "protocolscope.runs.storage")),
    ("record", ("protocolscope.episodes",)),
    ("games", ("protocolscope.games",)),
    ("model", ("protocolscope.model",)),
    ("algorithms", ("protocolscope.algorithms",)),
    ("config", ("protocolscope.config",)),
    ("runs", ("protocolscope.runs",)),
    ("execution", ("protocolscope.execution",)),
    ("training", ("protocolscope.training",)),
    ("interop", ("protocolscope.interop",)),
    ("sweep", ("protocolscope.sweep",)),
    ("cli", ("protocolscope.cli", "protocolscope")),
)
#: analysis is a side layer: it reads the record and plays policies through execution, and
#: reaches nothing of the model, the algorithms or training; reports sit above it and
#: above runs (they read run directories); training may hand a run to analysis's metric
#: tracker (a callback), nothing else reaches analysis or reports
ANALYSIS = ("protocolscope.analysis", ("utilities", "record", "execution"))
REPORTS = ("protocolscope.reports", ("utilities", "record", "games", "model", "algorithms",
                                     "config", "runs", "execution", "analysis"))
_STDLIB = set(sys.stdlib_module_names) | {"__future__"}


def layer_of(module: str) -> str:
    """The layer of ``module``: the layer whose prefix is the longest that matches it."""
    best, length = None, -1
    named = [*LAYERS, (ANALYSIS[0].split(".")[-1], (ANALYSIS[0],)),
             (REPORTS[0].split(".")[-1], (REPORTS[0],))]
    for name, prefixes in named:
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > length:
                best, length = name, len(prefix)
    assert best is not None, module
    return best


def test_every_module_imports_only_its_own_layer_and_those_below() -> None:
    order = {name: i for i, (name, _) in enumerate(LAYERS)}
    allowed = {"analysis": set(ANALYSIS[1]), "reports": set(REPORTS[1])}
    for name in order:
        allowed[name] = {other for other, j in order.items() if j <= order[name]}
    allowed["training"] |= {"analysis"}  # the metric tracker, a callback (training/callbacks.py)
    allowed["cli"] |= {"analysis", "reports"}
    allowed["sweep"] |= {"reports"}
    graph = import_graph(PACKAGE)
    # a package whose __init__ imports nothing (a docstring) is no edge of its own
    empty = {m for m, edges in graph.items() if not edges and (
        PACKAGE / m.removeprefix("protocolscope.").replace(".", "/") / "__init__.py").is_file()}
    wrong = {}
    for module, edges in graph.items():
        mine = layer_of(module)
        for edge in edges - empty:
            if layer_of(edge) not in allowed[mine] | {mine}:
                wrong.setdefault(module, set()).add(edge)
    assert wrong == {}


def test_games_never_reach_the_model_and_the_model_never_reaches_algorithms() -> None:
    graph = import_graph(PACKAGE)
    for module, edges in graph.items():
        if layer_of(module) == "games":
            assert {layer_of(e) for e in edges} <= {"utilities", "record", "games"}, module
        if layer_of(module) == "model":
            assert {layer_of(e) for e in edges} <= {"utilities", "model"}, module


def test_the_top_level_is_the_architecture() -> None:
    entries = sorted(p.name for p in PACKAGE.iterdir() if p.name != "__pycache__")
    assert entries == ["__init__.py", "algorithms", "analysis", "cli.py", "config.py",
                       "episodes.py", "errors.py", "execution", "games", "interop", "model",
                       "reports", "runs", "streams.py", "sweep", "training", "version.py"]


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


def test_the_record_is_data_only() -> None:
    """``episodes`` imports numpy and the leaf utilities, nothing of the trainer or the
    games."""
    graph = import_graph(PACKAGE)
    utilities = set(LAYERS[0][1])
    assert graph["protocolscope.episodes"] <= utilities | {"protocolscope.runs"}  # its docstring
    assert _third_party(PACKAGE / "episodes.py") == {"numpy"}
    for utility in utilities:
        assert graph[utility] <= {"protocolscope.errors"}
        path = PACKAGE / (utility.removeprefix("protocolscope.").replace(".", "/") + ".py")
        third = _third_party(path, top_level_only=True)
        assert third <= ({"torch"} if utility == "protocolscope.streams" else set()), utility


def test_analysis_and_a_record_load_no_model_algorithm_or_trainer() -> None:
    """In a fresh interpreter: ``import protocolscope.analysis``, then a record made by
    ``Episodes.from_arrays`` and an analysis of it, and no model, algorithm, training,
    execution or runs module (but crash-safe storage) is loaded."""
    code = """
import sys
import numpy as np
import protocolscope.analysis as analysis
from protocolscope.episodes import Episodes
rng = np.random.default_rng(0)
ep = Episodes.from_arrays(messages=rng.integers(0, 2, (50, 3, 2, 1)),
                          actions=rng.integers(0, 2, (50, 3, 2)),
                          rewards=rng.random((50, 3)), state={"x": rng.integers(0, 2, 50)})
analysis.message_entropy(ep)
heavy = sorted(m for m in sys.modules if m.startswith(("protocolscope.model",
    "protocolscope.algorithms", "protocolscope.training", "protocolscope.execution",
    "protocolscope.games", "protocolscope.config", "protocolscope.runs.checkpoint",
    "protocolscope.runs.rundir")))
print(heavy)
"""
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_no_deprecated_alias_is_left() -> None:
    """0.2.0 removed every deprecated name (CHANGELOG.md): nothing in the package warns of
    a move or keeps a table of moved names."""
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        for marker in ("DeprecationWarning", "moved_names", "MOVED = ", "importable from here"):
            assert marker not in text, f"{path.relative_to(PACKAGE)}: {marker}"
