"""Store upkeep: `verify` re-hashes every artifact; `gc` drops versions no recent run used."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from .catalog import Catalog
from .errors import UserError
from .lock import StoreLock
from .sources import DigestCache, cached_sha256
from .states import PRODUCED, RunStatus
from .store import CHUNK_META, MANIFEST, ArtifactStore


@dataclass
class Problem:
    path: Path
    problem: str

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


def mismatched_files(root: Path, files: dict[str, str], cache: DigestCache | None = None) -> list[tuple[str, str | None]]:
    """(relative path, its sha256 now, or None where it is missing) of each listed file that no longer has its
    recorded digest; with a cache, a file whose size and mtime it knows is not hashed again."""
    out = []
    for rel, digest in files.items():
        path = root / rel
        if not path.is_file():
            out.append((rel, None))
        elif (now := cached_sha256(path, path.stat(), cache)) != digest:
            out.append((rel, now))
    return out


def _check_files(root: Path, files: dict[str, str], skip: set[str]) -> list[Problem]:
    problems = [Problem(root / rel, "missing" if now is None else
                        f"corrupted: sha256 {now[:12]}…, manifest says {files[rel][:12]}…")
                for rel, now in mismatched_files(root, files)]
    listed = set(files) | skip
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        if path.relative_to(root).as_posix() not in listed:
            problems.append(Problem(path, "not listed in the manifest"))
    return problems


def verify(store: ArtifactStore) -> tuple[int, list[Problem]]:
    """Re-hash every artifact and chunk; returns (files checked, problems)."""
    checked, problems = 0, []
    for _, _, path in store.iter_artifacts():
        try:
            manifest = json.loads((path / MANIFEST).read_text())
        except (FileNotFoundError, ValueError) as exc:
            problems.append(Problem(path / MANIFEST, f"unreadable manifest ({exc})"))
            continue
        checked += len(manifest["files"])
        problems += _check_files(path, manifest["files"], {MANIFEST})
    for chunk_root in sorted(store.root.glob("*/.chunks/*")):
        try:
            meta = json.loads((chunk_root / CHUNK_META).read_text())
        except (FileNotFoundError, ValueError) as exc:
            problems.append(Problem(chunk_root / CHUNK_META, f"unreadable chunk metadata ({exc})"))
            continue
        checked += len(meta["files"])
        problems += _check_files(chunk_root, meta["files"], {CHUNK_META})
    return checked, problems


def latest_successful_state(catalog: Catalog) -> set[tuple[str, str]]:
    """(stage, key) of each dataset's stages in the most recent successful run that reached them (a run
    --until a stage leaves the later stages as the runs before made them)."""
    seen: set[tuple[str, str]] = set()
    keep: set[tuple[str, str]] = set()
    for run in catalog.runs():
        if run["status"] != RunStatus.OK:
            continue
        for r in catalog.run_stages(run["id"]):
            if r["key"] and r["state"] in PRODUCED and (run["dataset"], r["stage"]) not in seen:
                seen.add((run["dataset"], r["stage"]))
                keep.add((r["stage"], r["key"]))
    return keep


def gc(store: ArtifactStore, keep_last: int) -> list[Path]:
    """Remove artifacts and chunks that none of the last `keep_last` runs used and that are not the latest
    successful state (each dataset's stages as its most recent successful runs left them: a failed run
    never counts against what the runs before it made current); returns what went."""
    if keep_last < 1:
        raise UserError("--keep-last must be at least 1: the latest run's artifacts are always kept")
    removed: list[Path] = []
    with StoreLock(store.root):
        catalog = Catalog(store.catalog_path)
        try:
            keep: set[tuple[str, str]] = set()
            for run in catalog.runs(limit=keep_last):
                keep |= {(r["stage"], r["key"]) for r in catalog.run_stages(run["id"]) if r["key"]}
            keep |= latest_successful_state(catalog)
            kept_chunks: set[Path] = set()
            for stage, key, path in list(store.iter_artifacts()):
                if (stage, key) in keep:
                    kept_chunks |= {store.chunk_dir(stage, c.name) for c in (path / "chunks").glob("*")}
                    continue
                shutil.rmtree(path)
                catalog.forget_artifact(stage, key)
                removed.append(path)
            for chunk_root in sorted(store.root.glob("*/.chunks/*")):
                if chunk_root not in kept_chunks:
                    shutil.rmtree(chunk_root)
                    removed.append(chunk_root)
            for failed in sorted(store.root.glob("failed/*/*")) + sorted(store.root.glob("work/*/*")):
                if (failed.parent.name, failed.name) not in keep:
                    shutil.rmtree(failed)
                    removed.append(failed)
            if store.tmp_root.exists():
                for leftover in sorted(store.tmp_root.iterdir()):
                    shutil.rmtree(leftover) if leftover.is_dir() else leftover.unlink()
                    removed.append(leftover)
        finally:
            catalog.close()
    return removed
