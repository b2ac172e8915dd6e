"""The engine's layering, read from its source: no import cycle among pipeline modules, and no domain imports."""

from __future__ import annotations

import ast
from pathlib import Path

PIPELINE = Path(__file__).resolve().parents[1] / "pipeline"
DOMAIN_PACKAGES = {"stages", "calibration"}


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at top level or inside functions, as a dotted absolute name.

    `importlib.import_module("...")` with a literal name counts too: it is an import the reader cannot see.
    """
    package = path.parent.name
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package if node.level else ""  # the package is flat: relative imports are one level
            module = ".".join(p for p in (base, node.module or "") if p)
            # `from . import x` may import the submodule x; names that are not modules match nothing later
            out |= {module} | {f"{module}.{alias.name}" for alias in node.names}
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.add(node.args[0].value)
    return out


def module_graph() -> dict[str, set[str]]:
    """pipeline module -> the pipeline modules it imports (the package's __init__ left out: it imports nothing)."""
    modules = {f"pipeline.{p.stem}": p for p in PIPELINE.glob("*.py") if p.stem != "__init__"}
    return {name: {m for m in imported_modules(path) if m in modules and m != name} for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path that returns to its start, or None."""
    finished: set[str] = set()
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        if node in path:
            return path[path.index(node):] + [node]
        if node in finished:
            return None
        path.append(node)
        for dep in sorted(graph[node]):
            cycle = visit(dep)
            if cycle:
                return cycle
        path.pop()
        finished.add(node)
        return None

    for start in sorted(graph):
        cycle = visit(start)
        if cycle:
            return cycle
    return None


def test_pipeline_modules_import_no_cycle():
    cycle = find_cycle(module_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_find_cycle_reports_the_path():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_pipeline_imports_no_domain_package():
    offenders = {f"{path.name}: {module}" for path in sorted(PIPELINE.glob("*.py"))
                 for module in imported_modules(path) if module.split(".")[0] in DOMAIN_PACKAGES}
    assert not offenders, "pipeline knows no faces, but imports " + ", ".join(sorted(offenders))
