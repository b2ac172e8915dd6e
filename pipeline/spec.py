"""Dataset specs: which dag, where the sources are, and per-stage parameter overrides."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .dag import Dag, Stage, check_param_names, load_dag, resolve_params
from .yamlfile import YamlDocument, load_yaml, validation_error

DEFAULT_DAG = Path(__file__).resolve().parent.parent / "dag.yaml"


class DatasetSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    description: str = ""
    dag: str | None = Field(default=None, description="path of dag.yaml relative to this file; default: the project's")
    sources: dict[str, str] = Field(default={}, description="source name -> path relative to this file")
    params: dict[str, dict[str, Any]] = Field(default={}, description="stage -> param -> value")
    require_approval: list[str] = Field(default=[], description="stages whose dependents wait for a QA approval")


@dataclass
class Dataset:
    path: Path
    spec: DatasetSpec
    dag: Dag
    params: dict[str, dict[str, Any]]
    source_roots: dict[str, Path]

    @property
    def name(self) -> str:
        return self.spec.name


def _type_ok(default: Any, value: Any) -> bool:
    if default is None:
        return True
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float))
    if isinstance(default, int):
        return isinstance(value, int)
    return isinstance(value, type(default))


def _non_finite(value: Any, loc: tuple) -> tuple | None:
    """Where a NaN or infinite number hides in a param value (YAML's .nan, .inf), or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return loc
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    return next((hit for k, v in items if (hit := _non_finite(v, (*loc, k))) is not None), None)


def _resolve_params(doc: YamlDocument, spec: DatasetSpec, dag: Dag) -> dict[str, dict[str, Any]]:
    params = {name: dict(stage.spec.params) for name, stage in dag.stages.items()}
    for stage_name in spec.params:
        if stage_name not in dag.stages:
            raise doc.error(("params", stage_name), f"params for unknown stage {stage_name!r} (stages: {', '.join(dag.stages)})")
    bad = _non_finite(spec.params, ("params",))
    if bad is not None:
        raise doc.error(bad, f"param {'.'.join(map(str, bad[1:]))} must be a finite number (NaN and infinity are refused)")
    for stage_name, stage in dag.stages.items():
        overrides = spec.params.get(stage_name) or {}
        if stage.params_model is not None:
            params[stage_name] = _typed_params(doc, dag, stage, overrides)
            continue
        declared = stage.spec.params
        for key, value in overrides.items():
            loc = ("params", stage_name, key)
            if key not in declared:
                raise doc.error(loc, f"stage {stage_name!r} has no param {key!r} (params: {', '.join(declared) or 'none'})")
            if not _type_ok(declared[key], value):
                raise doc.error(loc, f"param {stage_name}.{key} must be {type(declared[key]).__name__}, "
                                     f"got {type(value).__name__} {value!r}")
            params[stage_name][key] = float(value) if isinstance(declared[key], float) else value
    return params


def _typed_params(doc: YamlDocument, dag: Dag, stage: Stage, overrides: dict[str, Any]) -> dict[str, Any]:
    """dag.yaml's params with the dataset's overrides, through the stage's model; an error names the
    line of the value that fails, in the dataset spec or in dag.yaml."""
    check_param_names(doc, ("params", stage.name), stage, overrides)
    docs = [(doc, ("params", stage.name), set(overrides))]
    if dag.doc is not None:
        docs.append((dag.doc, ("stages", stage.name, "params"), set(stage.spec.params)))
    return resolve_params(stage, {**stage.spec.params, **overrides}, docs)


def load_dataset(path: Path) -> Dataset:
    """Read a dataset spec and its dag; any problem is a SpecError naming file and line."""
    path = path.resolve()
    doc = load_yaml(path)
    if not isinstance(doc.data, dict):
        raise doc.error((), "a dataset spec must be a mapping with at least 'name'")
    try:
        spec = DatasetSpec.model_validate(doc.data)
    except ValidationError as exc:
        raise validation_error(doc, exc) from None
    dag_path = (path.parent / spec.dag) if spec.dag else DEFAULT_DAG
    if not dag_path.exists():
        raise doc.error(("dag",), f"dag file {dag_path} does not exist")
    dag = load_dag(dag_path)
    params = _resolve_params(doc, spec, dag)
    for i, name in enumerate(spec.require_approval):
        if name not in dag.stages:
            raise doc.error(("require_approval", i), f"require_approval names unknown stage {name!r}")
    roots = {name: (dag.root / p).resolve() for name, p in dag.file.sources.items()}
    roots.update({name: (path.parent / p).resolve() for name, p in spec.sources.items()})
    for stage in dag.stages.values():
        for source, use in stage.spec.sources.items():
            if source not in roots and not use.optional:
                raise doc.error(("sources",), f"stage {stage.name!r} reads source {source!r}, which this dataset does not give")
            if source in roots and not roots[source].exists() and not use.optional:
                loc = ("sources", source) if source in spec.sources else ("sources",)
                raise doc.error(loc, f"source {source!r}: {roots[source]} does not exist")
    return Dataset(path=path, spec=spec, dag=dag, params=params, source_roots=roots)
