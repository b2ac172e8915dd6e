"""Content digests and canonical forms; every cache key is built from these."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

KEY_LENGTH = 20  # hex digits of a stage or chunk key: 80 bits, ample for one store


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace, so equal values give equal text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def digest_parts(parts: Iterable[str]) -> str:
    """sha256 over parts separated by NUL (no part may contain NUL)."""
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode("utf-8"))
        h.update(b"\0")
    return h.hexdigest()


def key_of(value: Any) -> str:
    """A short key for any JSON-able value."""
    return digest_parts([canonical_json(value)])[:KEY_LENGTH]


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def tree_digest(file_digests: Mapping[str, str] | Iterable[tuple[str, str]]) -> str:
    """The digest of a set of files given as relative path -> sha256 (or (path, sha256) pairs, a path more than once)."""
    pairs = file_digests.items() if isinstance(file_digests, Mapping) else file_digests
    return digest_parts(f"{rel}\t{d}" for rel, d in sorted(pairs))
