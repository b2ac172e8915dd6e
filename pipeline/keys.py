"""Cache keys: pure functions of content (stage code, params, inputs' output digests, source digests)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from . import __version__
from .dag import Stage
from .executors import CHUNK_BLAS_THREADS
from .hashing import digest_parts, file_sha256, key_of
from .imports import import_closure, package_data_files

ENGINE_PACKAGES = ("pipeline",)  # versioned by pipeline.__version__, not by its files' digests


def code_version(stage: Stage) -> str:
    """Digest of every project module the stage and its params model import, directly or not
    (import_closure), its `code:` modules, the data files of the packages among them, the pipeline
    version and `version:`.

    Files are named relative to their root, so moving the checkout keeps the digest.
    """
    parts = [f"pipeline={__version__}", f"version={stage.spec.version or ''}"]
    modules = [stage.module, *stage.spec.code]
    if stage.spec.params_model:
        modules.append(stage.spec.params_model.split(":")[0])
    closure = import_closure(modules, stage.code_roots, exclude=ENGINE_PACKAGES)
    for source in sorted(closure.values(), key=lambda s: s.name):
        files = [source.path] if source.path is not None else []
        if source.folder is not None:
            files += package_data_files(source.folder)
        parts += [f"{path.relative_to(source.root).as_posix()}={file_sha256(path)}" for path in files]
    return digest_parts(parts)[:20]


def stage_key(stage: Stage, code: str, params: Mapping[str, Any], input_digests: Mapping[str, str],
              source_digests: Mapping[str, str]) -> str:
    return key_of({
        "stage": stage.name,
        "code": code,
        "params": params,
        "inputs": dict(input_digests),
        "sources": dict(source_digests),
        "source_use": {n: u.model_dump() for n, u in stage.spec.sources.items()},
        "fan_out": {**stage.spec.fan_out.model_dump(), "blas_threads": CHUNK_BLAS_THREADS} if stage.spec.fan_out else None,
    })


def chunk_key(stage: Stage, code: str, params: Mapping[str, Any], fixed_inputs: Mapping[str, str],
              source_digests: Mapping[str, str], items: Sequence[tuple[str, str]]) -> str:
    """A chunk's key: like the stage key, but itemised inputs enter only through their own items."""
    return key_of({
        "stage": stage.name,
        "code": code,
        "params": params,
        "fixed_inputs": dict(fixed_inputs),
        "sources": dict(source_digests),
        "items": [list(i) for i in items],
        "blas_threads": CHUNK_BLAS_THREADS,
    })
