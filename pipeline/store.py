"""The artifact store: `<store>/<stage>/<key>/` directories, each published complete by one rename.

Layout:
    <store>/catalog.sqlite            the catalog
    <store>/history.jsonl             finished runs and QA decisions, append-only (what a catalog rebuild replays)
    <store>/lock                      the writer's lock
    <store>/tmp/                      work in progress (removed on success; left by a crash, swept by gc)
    <store>/<stage>/<key>/            a finished artifact with manifest.json
    <store>/<stage>/.chunks/<key>/    finished chunks of a fan-out stage, hard-linked into artifacts
    <store>/failed/<stage>/<key>/     the log of a failed attempt
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import sys
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import UserError
from .hashing import file_sha256, tree_digest

MANIFEST = "manifest.json"
LOG = "log.txt"
CHUNK_META = "chunk.json"  # a chunk's items, metrics and timing: bookkeeping, not content
CHUNKS_DIR = "chunks"  # a fan-out artifact's chunks, each in chunks/<chunk key>/
REPORT_DIR = "report"
HISTORY = "history.jsonl"  # beside the catalog: finished runs and QA decisions, append-only


def is_content(rel: str) -> bool:
    """Files that are the artifact's output proper (what downstream reads); logs, reports and the manifest are not."""
    name = rel.rsplit("/", 1)[-1]
    return name not in (MANIFEST, LOG, CHUNK_META) and not rel.startswith(REPORT_DIR + "/")


def content_digest(files: dict[str, str]) -> str:
    """The digest downstream keys are made of: the content files, a chunk's by their place inside the chunk
    (`chunks/<chunk key>/<rel>` counts as `chunks/<rel>`), so that new code making the same output in every chunk,
    under new chunk keys, leaves this digest and every downstream key as they were."""
    return tree_digest((_without_chunk_key(rel), d) for rel, d in files.items() if is_content(rel))


def _without_chunk_key(rel: str) -> str:
    parts = rel.split("/", 2)
    return f"{CHUNKS_DIR}/{parts[2]}" if len(parts) == 3 and parts[0] == CHUNKS_DIR else rel


def hash_tree(root: Path, known: dict[str, str] | None = None) -> dict[str, str]:
    """relative path -> sha256 of every file under root except the manifest; `known` skips rehashing."""
    known = known or {}
    out: dict[str, str] = {}
    for dirpath, _, names in os.walk(root):
        for name in names:
            full = Path(dirpath) / name
            rel = full.relative_to(root).as_posix()
            if rel == MANIFEST:
                continue
            out[rel] = known.get(rel) or file_sha256(full)
    return dict(sorted(out.items()))


def link_tree(src: Path, dst: Path) -> None:
    """Hard-link every file of src into dst (copy where links are impossible)."""
    for dirpath, _, names in os.walk(src):
        target = dst / Path(dirpath).relative_to(src)
        target.mkdir(parents=True, exist_ok=True)
        for name in names:
            try:
                os.link(Path(dirpath) / name, target / name)
            except OSError:
                shutil.copy2(Path(dirpath) / name, target / name)


def replace_dir(tmp: Path, final: Path) -> None:
    """Atomically publish tmp as final; an existing final (a forced rerun) is swapped out first."""
    final.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(tmp, final)
        return
    except OSError:
        if not final.exists():
            raise
    old = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
    os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


class StoreNotWritable(UserError):
    """A command that must write found the store read-only (or otherwise unwritable)."""


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)  # no space left on the device; the user's quota exceeded


class DiskFull(UserError):
    """A stage (or a chunk) could not write its artifact: the filesystem is full. Exit code 2, as for bad input: the
    environment must change before the run can succeed."""


def disk_full_cause(exc: BaseException | None) -> OSError | None:
    """The OSError with errno ENOSPC or EDQUOT in exc or in what caused it (an exception raised while handling
    another, or re-raised from a worker process), or None."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in DISK_FULL:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def mount_point(path: Path) -> Path:
    """The mount point of the filesystem that holds path (or would hold it: missing parts are skipped)."""
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    while not os.path.ismount(path) and path != path.parent:
        path = path.parent
    return path


def disk_full_error(stage: str, cause: OSError, fallback: Path) -> DiskFull:
    """One message for a full disk: what the stage was writing, which filesystem to free and how much it has now."""
    path = Path(cause.filename) if cause.filename else fallback
    return DiskFull(disk_full_message(f"stage {stage!r} wrote {path}", path, cause.errno == errno.EDQUOT)
                    + "; nothing was stored for the stage")


def disk_full_message(doing: str, path: Path, quota: bool = False) -> str:
    """'no space left on device while <doing>: free space on <mount> (<free> of <size> now) and run again'."""
    mount = mount_point(path)
    try:
        st = os.statvfs(mount)
        room = f" ({_size(st.f_bavail * st.f_frsize)} free of {_size(st.f_blocks * st.f_frsize)} now)"
    except OSError:
        room = ""
    what = "disk quota exceeded" if quota else "no space left on device"
    return f"{what} while {doing}: free space on {mount}{room} and run again"


def _size(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} bytes"


class ArtifactLogHandler(logging.FileHandler):
    """The log file inside an artifact being written. On a full disk a log line cannot be written either: that
    is dropped quietly (the stage's own write fails too and says so), never printed as a logging traceback."""

    def handleError(self, record: logging.LogRecord) -> None:
        if disk_full_cause(sys.exc_info()[1]) is not None:
            return
        super().handleError(record)

    def close(self) -> None:
        try:
            super().close()
        except OSError as exc:  # the last lines could not be flushed: the disk is full
            if disk_full_cause(exc) is None:
                raise
            self.stream = None


class ArtifactStore:
    def __init__(self, root: Path):
        self.root = root.resolve()

    def require_writable(self, command: str) -> None:
        """Raise StoreNotWritable, naming the store, unless a file can be made in it and its catalog opened for
        writing (the store's folder is made where absent). Writes nothing that stays."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=self.root)
            os.close(fd)
            os.unlink(probe)
            for existing in (self.catalog_path, self.root / HISTORY):
                if existing.exists():
                    with open(existing, "r+b"):
                        pass
        except OSError as exc:
            raise StoreNotWritable(
                f"the store {self.root} is not writable ({exc.strerror or exc}), and `facestudio {command}` writes "
                "into it. Make it writable, or name another store with --store; status, show, lineage, report "
                "and verify only read it") from None

    @property
    def tmp_root(self) -> Path:
        return self.root / "tmp"

    @property
    def catalog_path(self) -> Path:
        return self.root / "catalog.sqlite"

    def artifact_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def chunk_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / ".chunks" / key

    def work_dir(self, stage: str, key: str) -> Path:
        """Scratch that outlives a failed or interrupted run of one stage key (e.g. training checkpoints)."""
        return self.root / "work" / stage / key

    def failed_dir(self, stage: str, key: str) -> Path:
        return self.root / "failed" / stage / key

    def new_tmp(self, label: str) -> Path:
        self.tmp_root.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f"{label}-", dir=self.tmp_root))

    def manifest(self, stage: str, key: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.artifact_dir(stage, key) / MANIFEST).read_text())
        except (FileNotFoundError, ValueError):
            return None

    def publish(self, tmp: Path, manifest: dict[str, Any]) -> Path:
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True))
        final = self.artifact_dir(manifest["stage"], manifest["key"])
        replace_dir(tmp, final)
        return final

    def iter_artifacts(self) -> Iterator[tuple[str, str, Path]]:
        if not self.root.exists():
            return
        for stage_dir in sorted(self.root.iterdir()):
            if not stage_dir.is_dir() or stage_dir.name in ("tmp", "failed", "work"):
                continue
            for art in sorted(stage_dir.iterdir()):
                if art.is_dir() and not art.name.startswith("."):
                    yield stage_dir.name, art.name, art
