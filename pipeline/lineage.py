"""Lineage: what an artifact was made from, all the way up, read from the catalog."""

from __future__ import annotations

import time
from typing import Any

from .catalog import Catalog
from .store import ArtifactStore


def lineage_tree(catalog: Catalog, store: ArtifactStore, stage: str, key: str) -> dict[str, Any]:
    row = catalog.artifact(stage, key)
    manifest = store.manifest(stage, key) or {}
    created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(row["created"])) if row else "?"
    return {
        "stage": stage, "key": key, "digest": row["digest"] if row else None, "created": created,
        "code_version": row["code_version"] if row else None,
        "sources": manifest.get("sources", {}),
        "inputs": [lineage_tree(catalog, store, e["input_stage"], e["input_key"]) for e in catalog.inputs_of(stage, key)],
    }
