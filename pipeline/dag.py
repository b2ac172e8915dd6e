"""dag.yaml: the stage graph, parsed into typed objects and validated with errors naming the line."""

from __future__ import annotations

import ast
import importlib
import importlib.machinery
import importlib.util
import re
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from .checks import CheckSpec
from .imports import find_module
from .yamlfile import YamlDocument, load_yaml, validation_error

STAGE_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
RESERVED_NAMES = {"tmp", "failed", "catalog", "lock"}
FUNCTION_REF = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


class FanOut(BaseModel):
    """Per-item work: the engine splits `items(ctx)` into chunks and caches each chunk on its own."""

    model_config = ConfigDict(extra="forbid")
    item: str = Field(description="what one item is, e.g. frame")
    chunk_size: int = Field(ge=1)
    over: list[str] | None = Field(default=None, description="inputs whose items are listed; default: the first input")
    items: str = Field(default="items", description="function in the stage module listing the items")
    chunk: str = Field(default="run_chunk", description="function in the stage module computing one chunk")


class SourceUse(BaseModel):
    """Which files of a named dataset source a stage reads; their content enters its key."""

    model_config = ConfigDict(extra="forbid")
    include: list[str] = ["**"]
    exclude: list[str] = []
    optional: bool = False


class StageSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run: str
    description: str = ""
    inputs: list[str] = []
    sources: dict[str, SourceUse] = {}
    params: dict[str, Any] = {}
    fan_out: FanOut | None = None
    checks: list[CheckSpec] = []
    params_model: str | None = Field(
        default=None, description="'module:Class', a pydantic model of the params: types, choices, defaults")
    version: str | None = None
    code: list[str] = Field(default=[], description="modules that imports cannot show (a script run in a subprocess): "
                                                    "they and what they import enter the code digest too")
    select: dict[str, list[str]] = Field(
        default={}, description="input -> globs: the stage reads only these files of that input, and only they enter its key")

    @field_validator("run", "params_model")
    @classmethod
    def _ref(cls, value: str | None, info: ValidationInfo) -> str | None:
        if value is not None and not FUNCTION_REF.match(value):
            what = "function" if info.field_name == "run" else "Class"
            raise ValueError(f"{info.field_name} {value!r} must be 'package.module:{what}'")
        return value

    @field_validator("sources", mode="before")
    @classmethod
    def _source_list(cls, value: Any) -> Any:
        if isinstance(value, list):
            return {name: {} for name in value}
        return value


class DagFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    pythonpath: list[str] = Field(default=[], description="folders, relative to dag.yaml, holding stage modules")
    sources: dict[str, str] = Field(default={}, description="default source paths relative to dag.yaml")
    benchmarks: list[str] = Field(default=[], description="modules registering `facestudio bench` benchmarks")
    commands: list[str] = Field(default=[], description="modules adding commands to `facestudio` (add_commands(subparsers))")
    stages: dict[str, StageSpec]


@dataclass
class Stage:
    name: str
    spec: StageSpec
    code_roots: tuple[Path, ...] = ()  # where the stage's project modules are looked up (pipeline.imports)
    params_model: type[BaseModel] | None = None

    @property
    def module(self) -> str:
        return self.spec.run.split(":")[0]

    @property
    def function(self) -> str:
        return self.spec.run.split(":")[1]

    @property
    def over(self) -> list[str]:
        fan = self.spec.fan_out
        if fan is None:
            return []
        return fan.over if fan.over is not None else self.spec.inputs[:1]


@dataclass
class Dag:
    path: Path
    file: DagFile
    stages: dict[str, Stage]
    order: list[str]
    doc: YamlDocument | None = None  # where each value stands, for errors about params found later

    @property
    def root(self) -> Path:
        return self.path.parent

    @cached_property
    def pythonpath(self) -> list[str]:
        return [str((self.root / p).resolve()) for p in self.file.pythonpath]

    def dependents(self, name: str) -> set[str]:
        """All stages downstream of name."""
        out: set[str] = set()
        frontier = [name]
        while frontier:
            current = frontier.pop()
            for other in self.stages.values():
                if current in other.spec.inputs and other.name not in out:
                    out.add(other.name)
                    frontier.append(other.name)
        return out

    def ancestors(self, name: str) -> set[str]:
        out: set[str] = set()
        frontier = [name]
        while frontier:
            for inp in self.stages[frontier.pop()].spec.inputs:
                if inp not in out:
                    out.add(inp)
                    frontier.append(inp)
        return out


def ensure_pythonpath(paths: list[str]) -> None:
    for p in reversed(paths):
        if p not in sys.path:
            sys.path.insert(0, p)


def module_root(module: str) -> Path | None:
    """The folder holding a module's top-level package, found without importing anything."""
    spec = _find_spec(module.split(".")[0])
    if spec is None:
        return None
    if spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0]).parent
    return Path(spec.origin).parent if spec.origin else None


def _load_params_model(doc: YamlDocument, loc: tuple, ref: str) -> type[BaseModel]:
    module, name = ref.split(":")
    try:
        model = getattr(importlib.import_module(module), name, None)
    except ImportError as exc:
        raise doc.error(loc, f"params_model {ref!r}: cannot import {module!r}: {exc}") from None
    if not (isinstance(model, type) and issubclass(model, BaseModel)):
        raise doc.error(loc, f"params_model {ref!r} is not a pydantic model")
    return model


def _top_level_functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    names |= {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
    names |= {a.asname or a.name for n in tree.body if isinstance(n, ast.ImportFrom) for a in n.names}
    return names


def _find_spec(module: str) -> importlib.machinery.ModuleSpec | None:
    try:
        return importlib.util.find_spec(module)
    except (ModuleNotFoundError, ValueError):
        return None


def _check_function(doc: YamlDocument, loc: tuple, module: str, function: str) -> None:
    spec = _find_spec(module)
    if spec is None or spec.origin is None:
        raise doc.error(loc, f"module {module!r} not found (pythonpath: {sys.path[:3]}...)")
    if function not in _top_level_functions(Path(spec.origin)):
        raise doc.error(loc, f"module {module!r} ({spec.origin}) has no function {function!r}")


def _topological_order(doc: YamlDocument, stages: dict[str, Stage]) -> list[str]:
    indegree = {name: len(set(s.spec.inputs)) for name, s in stages.items()}
    order: list[str] = []
    ready = [name for name in stages if indegree[name] == 0]
    while ready:
        name = ready.pop(0)
        order.append(name)
        for other in stages.values():
            if name in other.spec.inputs:
                indegree[other.name] -= 1
                if indegree[other.name] == 0:
                    ready.append(other.name)
    if len(order) < len(stages):
        left = [n for n in stages if n not in order]
        cycle = _find_cycle(stages, left)
        raise doc.error(("stages", cycle[0], "inputs"), f"cycle in the stage graph: {' -> '.join(cycle)}")
    return order


def _find_cycle(stages: dict[str, Stage], left: list[str]) -> list[str]:
    path: list[str] = [left[0]]
    while True:
        nxt = next(i for i in stages[path[-1]].spec.inputs if i in left)
        if nxt in path:
            return path[path.index(nxt):] + [nxt]
        path.append(nxt)


def check_param_names(doc: YamlDocument, loc: tuple, stage: Stage, names: Iterable[str]) -> None:
    """A SpecError at the line of the first name the stage's params model does not have, listing those it has."""
    assert stage.params_model is not None
    fields = stage.params_model.model_fields
    for key in names:
        if key not in fields:
            raise doc.error(loc + (key,), f"stage {stage.name!r} has no param {key!r} (params: {', '.join(fields)})")


def resolve_params(stage: Stage, values: dict[str, Any], docs: list[tuple[YamlDocument, tuple, set[str]]]) -> dict[str, Any]:
    """Validate params against the stage's model; the full params (defaults filled in) as JSON values.

    docs: (document, location of the stage's params in it, the names it gives), the dataset spec first;
    a bad value is a SpecError at the line of the document that gave it (the first document where the
    value is no one's, e.g. a missing required param). Unknown names: check_param_names, first.
    """
    assert stage.params_model is not None
    try:
        return stage.params_model.model_validate(values).model_dump(mode="json")
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        doc, base, _ = next((d for d in docs if loc and loc[0] in d[2]), docs[0])
        where = ".".join(str(p) for p in loc)
        name = f"param {stage.name}.{where}" if where else f"params of {stage.name}"
        raise doc.error(base + loc, f"{name}: {err['msg']}") from None


def load_dag(path: Path) -> Dag:
    """Parse and validate dag.yaml; every problem is a SpecError naming the line."""
    path = path.resolve()
    doc = load_yaml(path)
    if not isinstance(doc.data, dict):
        raise doc.error((), "dag.yaml must be a mapping with a 'stages' key")
    try:
        dag_file = DagFile.model_validate(doc.data)
    except ValidationError as exc:
        raise validation_error(doc, exc) from None
    stages = {name: Stage(name, spec) for name, spec in dag_file.stages.items()}
    for name, stage in stages.items():
        loc = ("stages", name)
        if not STAGE_NAME.match(name) or name in RESERVED_NAMES:
            raise doc.error(loc, f"stage name {name!r} must match [a-z][a-z0-9_]* and not be one of {sorted(RESERVED_NAMES)}")
        for i, inp in enumerate(stage.spec.inputs):
            if inp not in stages:
                raise doc.error(loc + ("inputs", i), f"stage {name!r}: unknown input {inp!r} (stages: {', '.join(stages)})")
        for inp in stage.spec.select:
            if inp not in stage.spec.inputs:
                raise doc.error(loc + ("select", inp), f"stage {name!r}: select names {inp!r}, which is not an input")
        fan = stage.spec.fan_out
        if fan is not None:
            if not stage.spec.inputs:
                raise doc.error(loc + ("fan_out",), f"stage {name!r}: fan_out needs at least one input to list items from")
            for inp in stage.over:
                if inp not in stage.spec.inputs:
                    raise doc.error(loc + ("fan_out", "over"),
                                    f"stage {name!r}: fan_out.over names {inp!r}, which is not an input")
    dag = Dag(path=path, file=dag_file, stages=stages, order=[], doc=doc)
    ensure_pythonpath(dag.pythonpath)
    roots = [Path(p) for p in dag.pythonpath] + [dag.root]
    for name, stage in stages.items():
        loc = ("stages", name)
        _check_function(doc, loc + ("run",), stage.module, stage.function)
        if stage.spec.fan_out is not None:
            _check_function(doc, loc + ("fan_out",), stage.module, stage.spec.fan_out.items)
            _check_function(doc, loc + ("fan_out",), stage.module, stage.spec.fan_out.chunk)
        own = [r for r in (module_root(m) for m in (stage.module, *stage.spec.code)) if r is not None]
        stage.code_roots = tuple(dict.fromkeys(roots + own))
        for i, extra in enumerate(stage.spec.code):
            if find_module(extra, stage.code_roots) is None:
                raise doc.error(loc + ("code", i), f"stage {name!r}: code module {extra!r} not found")
        if stage.spec.params_model is not None:
            stage.params_model = _load_params_model(doc, loc + ("params_model",), stage.spec.params_model)
            check_param_names(doc, loc + ("params",), stage, stage.spec.params)
    dag.order = _topological_order(doc, stages)
    return dag
