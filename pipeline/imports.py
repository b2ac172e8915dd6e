"""Which project modules a module imports, directly or not, read from its import statements.

A stage's code version hashes this closure, so no hand-written list of modules can be wrong. Modules
are found by parsing (`ast`), never by importing them: a module that fails to import, or is slow to,
still gets a digest. Import statements inside functions count too (the stages import their domain
code lazily), so the closure errs on the side of too much, never too little.

A module is a project module when it lies under one of the given roots (the folder of dag.yaml and its
`pythonpath`); everything else (the standard library, site-packages) is outside the closure.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path


@dataclass(frozen=True)
class ModuleSource:
    """A project module found on disk: `path` is its .py file (None for a namespace package)."""

    name: str
    root: Path
    path: Path | None
    is_package: bool

    @property
    def folder(self) -> Path | None:
        """The package's folder, where its data files live (None for a plain module)."""
        if not self.is_package:
            return None
        return self.root.joinpath(*self.name.split("."))


def find_module(name: str, roots: Sequence[Path]) -> ModuleSource | None:
    """The project module `name` under the first root that holds it, or None."""
    parts = name.split(".")
    for root in roots:
        base = root.joinpath(*parts)
        if (base / "__init__.py").is_file():
            return ModuleSource(name, root, base / "__init__.py", True)
        if base.with_suffix(".py").is_file():
            return ModuleSource(name, root, base.with_suffix(".py"), False)
        if base.is_dir() and any(base.glob("*.py")):
            return ModuleSource(name, root, None, True)
    return None


ImportStatement = tuple[int, str, tuple[str, ...], bool]  # level, module, names, runs when the module loads


# An import is a statement, so only nodes that hold statements are walked, not expressions (a tenth of the nodes)
BODIES = (ast.stmt, ast.excepthandler, ast.match_case)


@lru_cache(maxsize=4096)
def _parsed_imports(path: Path, mtime_ns: int, size: int) -> tuple[ImportStatement, ...]:
    """Every import statement of a file; cached per file version."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    out: list[ImportStatement] = []

    def visit(node: ast.AST, at_load: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend((0, alias.name, (), at_load) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                out.append((child.level, child.module or "", tuple(a.name for a in child.names if a.name != "*"), at_load))
            elif isinstance(child, BODIES):
                # a function's body runs when it is called, not when its module is imported
                visit(child, at_load and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    visit(tree, True)
    return tuple(out)


def imported_names(module: ModuleSource, at_load_only: bool = False) -> set[str]:
    """Absolute names a module imports: `from a import b` yields `a` and the candidate submodule `a.b`.

    at_load_only: only the statements that run when the module is imported, not those in functions.
    """
    if module.path is None:
        return set()
    stat = module.path.stat()
    package = module.name if module.is_package else module.name.rpartition(".")[0]
    out: set[str] = set()
    for level, target, names, at_load in _parsed_imports(module.path, stat.st_mtime_ns, stat.st_size):
        if at_load_only and not at_load:
            continue
        if level:
            anchor = package.split(".")
            anchor = anchor[:len(anchor) - (level - 1)] if level > 1 else anchor
            target = ".".join([*anchor, target] if target else anchor)
        if not target:
            continue
        out.add(target)
        out |= {f"{target}.{n}" for n in names}
    return out


def import_closure(modules: Iterable[str], roots: Sequence[Path], exclude: Sequence[str] = ()) -> dict[str, ModuleSource]:
    """Every project module that `modules` import, transitively, themselves included (name -> source).

    A module imported by name counts with all its import statements (its functions may run); a
    package that is only loaded on the way to one of its submodules counts with the statements that
    run at load, since nothing of it is called. `exclude` names top-level packages left out (the
    engine, versioned on its own). A requested module that is not found raises ModuleNotFoundError;
    an imported name that is not a project module (a third-party package, or an attribute that
    `from a import b` names) is skipped.
    """
    found: dict[str, ModuleSource] = {}
    followed: dict[str, bool] = {}  # name -> whether all of its statements were followed
    frontier: list[tuple[str, bool]] = [(m, True) for m in modules]
    requested = set(modules)
    while frontier:
        name, named = frontier.pop()
        parts = name.split(".")
        for depth in range(1, len(parts) + 1):
            part = ".".join(parts[:depth])
            full = named and depth == len(parts)
            if part.split(".")[0] in exclude:
                break
            if part not in found:
                source = find_module(part, roots)
                if source is None:
                    if part == name and name in requested:
                        raise ModuleNotFoundError(f"module {name!r} not found under {', '.join(map(str, roots))}")
                    break
                found[part] = source
            if followed.get(part, False) or (part in followed and not full):
                continue
            followed[part] = full
            frontier += [(n, True) for n in imported_names(found[part], at_load_only=not full)]
    return found


def package_data_files(folder: Path) -> list[Path]:
    """A package's files that are not Python modules (templates, tables), in the folder and in its
    subfolders that are not packages themselves; caches and compiled files are left out."""
    out = []
    for path in sorted(folder.iterdir()):
        if path.name == "__pycache__":
            continue
        if path.is_dir():
            if not (path / "__init__.py").exists() and not any(path.glob("*.py")):
                out += package_data_files(path)
        elif path.suffix not in (".py", ".pyc", ".pyo"):
            out.append(path)
    return out
