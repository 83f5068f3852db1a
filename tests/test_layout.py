"""The package's layout: no import cycle, and only the stages, the orchestrator, the report and the
commands see a workspace."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "recon"

# what may import recon.workspace: the run's own code, and the commands and report that read a workspace
WORKSPACE_READERS = ("recon.stages", "recon.cli", "recon.report", "recon.pipeline", "recon.workspace")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, modules: set[str], deferred: bool) -> set[str]:
    """The recon modules that importing ``path`` imports at once (module level), with the packages above
    them, which Python imports first; with ``deferred``, also those imported inside functions."""
    found = set()
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree) if deferred else tree.body:
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for name in names:
            parts = name.split(".")
            found |= {".".join(parts[:k]) for k in range(1, len(parts) + 1)} & modules
    return found


def import_graph(deferred: bool = False) -> dict[str, set[str]]:
    paths = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(paths)
    return {name: imports(path, modules, deferred) - {name} for name, path in paths.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_itself_through_others():
    """No cycle at import time, nor through the imports deferred into functions (a deferred import that
    closes a cycle only hides it)."""
    graph = import_graph()
    assert "recon.geometry.verification" in graph["recon.stages.geometry"]
    assert cycles(graph) == []
    deferred = import_graph(deferred=True)
    assert "recon.stages.dense" in deferred["recon.stages.mesh"]
    assert cycles({name: {m for m in found if not name.startswith(m + ".")} for name, found in deferred.items()}) == []


def test_the_cycle_check_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_only_stages_commands_and_the_report_see_the_workspace():
    """Core modules take arrays and typed objects: none imports recon.workspace, even inside a function."""
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        name = module_name(path)
        if name.startswith(WORKSPACE_READERS):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module == "recon.workspace":
                offenders.append(name)
    assert offenders == []
