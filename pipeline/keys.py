"""Cache keys: pure functions of content (stage code, params, inputs' output digests, source digests)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from . import __version__
from .dag import Stage, module_files
from .hashing import digest_parts, file_sha256, key_of


def code_version(stage: Stage) -> str:
    """Digest of the stage's own source files, its `code:` modules, the pipeline version and `version:`.

    Files are named relative to their module's folder, so moving the checkout keeps the digest.
    """
    parts = [f"pipeline={__version__}", f"version={stage.spec.version or ''}"]
    for module in [stage.module, *stage.spec.code]:
        files = module_files(module)
        base = files[0].parent if len(files) == 1 else _common_parent(files)
        for path in files:
            parts.append(f"{module}:{path.relative_to(base).as_posix()}={file_sha256(path)}")
    return digest_parts(parts)[:20]


def _common_parent(files: Sequence[Path]) -> Path:
    base = files[0].parent
    while not all(base in f.parents for f in files):
        base = base.parent
    return base


def stage_key(stage: Stage, code: str, params: Mapping[str, Any], input_digests: Mapping[str, str],
              source_digests: Mapping[str, str]) -> str:
    return key_of({
        "stage": stage.name,
        "code": code,
        "params": params,
        "inputs": dict(input_digests),
        "sources": dict(source_digests),
        "source_use": {n: u.model_dump() for n, u in stage.spec.sources.items()},
        "fan_out": stage.spec.fan_out.model_dump() if stage.spec.fan_out else None,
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
    })
