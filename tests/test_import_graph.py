"""The import graph of src/aortaiga: no cycles, and the spline core imports only its leaves.

Every module is parsed (not imported); every ``import``/``from ... import`` counts, including
function-local ones and relative ones (resolved against the importing module's package).
``from package import name`` is an edge to ``package.name`` when that is a module, otherwise
to ``package``. A package's ``__init__`` running before its submodules is not an edge (it
would make every package a cycle with its own submodules).
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "aortaiga"
# compiled modules (setup.py), nodes without imports whether or not they are built here
EXTENSIONS = ("aortaiga.splines._span_kernels",)


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _module_names(modules: dict[str, Path]) -> set[str]:
    return set(modules) | set(EXTENSIONS)


def _imports(name: str, path: Path, modules: set[str]) -> set[str]:
    """The aortaiga modules that module ``name`` (file ``path``) imports."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            targets = [f"{stem}.{alias.name}" if f"{stem}.{alias.name}" in modules else stem
                       for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:  # `import a.b.c` of a name in a.b
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    names = _module_names(modules)
    graph = {name: _imports(name, path, names) for name, path in modules.items()}
    graph.update({name: set() for name in EXTENSIONS})
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (as a path that returns to its start), or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start)
            if found:
                return found
    return None


def test_the_graph_is_read_from_every_module():
    graph = _graph()
    assert "aortaiga.splines.span_ops" in graph and "aortaiga._config" in graph
    # a relative, a function-local and a `from package import module` import all count
    assert "aortaiga.splines.basis" in graph["aortaiga.splines.span_ops"]
    assert "aortaiga.splines._ffi" in graph["aortaiga._exported"]
    assert "aortaiga._exported" in graph["aortaiga._cache"]


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_there_are_no_import_cycles():
    assert _cycle(_graph()) is None


def test_the_spline_core_imports_only_its_leaves():
    graph = _graph()
    allowed = {"aortaiga._config", "aortaiga.errors", "aortaiga._budget", "aortaiga._resources",
               "aortaiga._spline_checks"}
    for name, targets in graph.items():
        if name.startswith("aortaiga.splines"):
            outside = {t for t in targets if not t.startswith("aortaiga.splines")} - allowed
            assert not outside, f"{name} imports {sorted(outside)}"


def test_the_precision_and_kernel_status_modules_are_leaves():
    graph = _graph()
    assert graph["aortaiga._config"] <= {"aortaiga.errors"}
    assert graph["aortaiga.splines._ffi"] <= {"aortaiga.splines._span_kernels"}
