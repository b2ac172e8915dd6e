"""Source files of a dataset: glob selection and content digests with a stat cache (as DVC does)."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Protocol

from .errors import UserError
from .hashing import file_sha256, tree_digest


class DigestCache(Protocol):
    def lookup(self, path: str, size: int, mtime_ns: int) -> str | None: ...
    def remember(self, path: str, size: int, mtime_ns: int, digest: str) -> None: ...


def cached_sha256(path: Path, st: os.stat_result, cache: DigestCache | None) -> str:
    """The file's sha256: from the cache where it knows the file's size and mtime, else hashed (and remembered)."""
    digest = cache.lookup(str(path), st.st_size, st.st_mtime_ns) if cache else None
    if digest is None:
        digest = file_sha256(path)
        if cache:
            cache.remember(str(path), st.st_size, st.st_mtime_ns, digest)
    return digest


@lru_cache(maxsize=256)
def glob_regex(pattern: str) -> re.Pattern[str]:
    """A glob over relative POSIX paths: `*` and `?` stay within a folder, `**` crosses folders."""
    out, i = [], 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out.append("(?:.*/)?")
            i += 3
        elif pattern.startswith("**", i):
            out.append(".*")
            i += 2
        elif pattern[i] == "*":
            out.append("[^/]*")
            i += 1
        elif pattern[i] == "?":
            out.append("[^/]")
            i += 1
        else:
            out.append(re.escape(pattern[i]))
            i += 1
    return re.compile("".join(out) + r"\Z")


def _walk(root: Path) -> list[tuple[str, os.stat_result]]:
    """Every regular file under root (hidden names skipped) as (relative POSIX path, stat).

    Symbolic links are followed only inside the source folder: a link whose target lies outside it, a link
    that closes a loop and a dangling link are each a UserError naming the link, so nothing from outside a
    recording ever enters a key or an artifact, and a loop cannot run the walk forever."""
    if root.is_file():
        return [(root.name, root.stat())]
    real_root = root.resolve()
    found: list[tuple[str, os.stat_result]] = []
    # each folder to visit with the real folders above it: entering one of those again is a loop
    stack: list[tuple[str, Path, frozenset[Path]]] = [("", root, frozenset({real_root}))]
    while stack:
        prefix, folder, above = stack.pop()
        with os.scandir(folder) as entries:
            for entry in entries:
                if entry.name.startswith("."):
                    continue
                rel = prefix + entry.name
                if entry.is_symlink():
                    target = Path(entry.path).resolve()
                    if not target.is_relative_to(real_root):
                        raise UserError(f"{entry.path}: a symbolic link out of the source folder {root} (to {target}); "
                                        "copy the files in, or point the dataset spec at the folder that holds them")
                    if not target.exists():
                        raise UserError(f"{entry.path}: a dangling symbolic link (to {target})")
                if entry.is_dir():
                    real = Path(entry.path).resolve()
                    if real in above:
                        raise UserError(f"{entry.path}: a symbolic link loop (it leads back to {real})")
                    stack.append((rel + "/", Path(entry.path), above | {real}))
                elif entry.is_file():
                    found.append((rel, entry.stat()))
    return sorted(found)


@dataclass
class SourceSet:
    """The selected files of one source: relative path -> sha256. `root` is None when absent."""

    name: str
    root: Path | None
    files: dict[str, str] = field(default_factory=dict)

    def path(self, rel: str) -> Path:
        if self.root is None:
            raise FileNotFoundError(f"source {self.name!r} is not given by this dataset")
        return self.root if self.root.is_file() else self.root / rel

    @property
    def digest(self) -> str:
        return tree_digest(self.files)


def select_sources(name: str, root: Path | None, include: list[str], exclude: list[str],
                   cache: DigestCache | None) -> SourceSet:
    if root is None or not root.exists():
        return SourceSet(name, None, {})
    inc = [glob_regex(p) for p in include]
    exc = [glob_regex(p) for p in exclude]
    files: dict[str, str] = {}
    for rel, st in _walk(root):
        if not any(r.match(rel) for r in inc) or any(r.match(rel) for r in exc):
            continue
        files[rel] = cached_sha256(root if root.is_file() else root / rel, st, cache)
    return SourceSet(name, root, files)
