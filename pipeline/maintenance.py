"""Store upkeep: `verify` re-hashes every artifact and checks the catalog; `gc` drops versions no recent run
used; `rebuild_catalog` makes a new catalog from the artifacts' manifests and history.jsonl."""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .catalog import REBUILD_COMMAND, Catalog, catalog_problem
from .errors import UserError
from .lock import StoreLock
from .sources import DigestCache, cached_sha256
from .states import PRODUCED, RunStatus
from .store import CHUNK_META, HISTORY, MANIFEST, ArtifactStore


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
    """Re-hash every artifact and chunk and check the catalog file; returns (files checked, problems). Reads only."""
    checked, problems = 0, []
    why = catalog_problem(store.catalog_path)
    if why:
        problems.append(Problem(store.catalog_path, f"damaged ({why}); the artifacts' manifests can rebuild it: "
                                                    f"{REBUILD_COMMAND.format(root=store.root)}"))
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


@dataclass
class GcResult:
    removed: list[Path] = field(default_factory=list)
    unjudged: list[Path] = field(default_factory=list)  # kept: made by runs the catalog has no record of


def gc(store: ArtifactStore, keep_last: int) -> GcResult:
    """Remove artifacts and chunks that none of the last `keep_last` runs used and that are not the latest
    successful state (each dataset's stages as its most recent successful runs left them: a failed run
    never counts against what the runs before it made current); returns what went.

    An artifact made by a run the catalog does not record (a catalog rebuilt without its history) cannot be
    judged, and is kept (`unjudged`)."""
    if keep_last < 1:
        raise UserError("--keep-last must be at least 1: the latest run's artifacts are always kept")
    result = GcResult()
    removed = result.removed
    with StoreLock(store.root):
        catalog = Catalog(store.catalog_path)
        try:
            keep: set[tuple[str, str]] = set()
            for run in catalog.runs(limit=keep_last):
                keep |= {(r["stage"], r["key"]) for r in catalog.run_stages(run["id"]) if r["key"]}
            keep |= latest_successful_state(catalog)
            known_runs = {r["id"] for r in catalog.runs()}
            kept_chunks: set[Path] = set()
            for stage, key, path in list(store.iter_artifacts()):
                row = catalog.artifact(stage, key)
                made_by = row["run_id"] if row else (store.manifest(stage, key) or {}).get("run_id")
                unjudged = made_by not in known_runs
                if unjudged and (stage, key) not in keep:
                    result.unjudged.append(path)
                if (stage, key) in keep or unjudged:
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
    return result


@dataclass
class Rebuilt:
    """What `rebuild_catalog` did, and what it could not bring back."""

    moved_to: Path | None  # the old catalog, set aside
    damage: str | None  # what was wrong with it (None: sound, or absent)
    artifacts: int = 0
    stages: int = 0
    skipped: list[Problem] = field(default_factory=list)  # artifact folders whose manifest could not be read
    history: bool = False  # history.jsonl was there to replay
    runs: int = 0
    approvals: int = 0
    bad_lines: int = 0
    lost_runs: list[int] = field(default_factory=list)  # run ids the manifests name but history.jsonl lacks

    def lines(self) -> list[str]:
        """The command's report: what was rebuilt, from where, and what was not."""
        out = []
        if self.moved_to:
            out.append(f"the old catalog ({self.damage or 'sound'}) is now {self.moved_to}")
        out.append(f"rebuilt {self.artifacts} artifacts of {self.stages} stages from their manifests: "
                   "keys, digests, code versions, params, metrics, inputs (lineage)")
        out += [f"skipped {p}" for p in self.skipped]
        if self.history:
            skipped = f"; {self.bad_lines} unreadable lines skipped" if self.bad_lines else ""
            out.append(f"replayed {HISTORY}: {self.runs} runs (their stages' states, messages and check results) "
                       f"and {self.approvals} QA decisions{skipped}")
        else:
            out.append(f"not rebuilt: no {HISTORY} in the store, so the run history, the check results and the QA "
                       "approvals are lost (approve again with `facestudio qa approve`); `status` cannot say what "
                       "changed since a stale stage's last version, and gc keeps every artifact of the lost runs")
        if self.lost_runs and self.history:
            shown = ", ".join(map(str, self.lost_runs[:10])) + (" …" if len(self.lost_runs) > 10 else "")
            out.append(f"not rebuilt: runs {shown}, which made artifacts but never finished (or their lines are "
                       f"missing from {HISTORY}); their artifacts are in the catalog, gc keeps them")
        out.append("not rebuilt: the stat cache of source files (the next run hashes the sources once again)")
        return out


def rebuild_catalog(store: ArtifactStore) -> Rebuilt:
    """Set the catalog aside (as catalog.sqlite.corrupt-<time>, or .old-<time> when it was sound) and make a new
    one: every artifact folder's manifest.json gives its entry (digest, code version, params, metrics, inputs),
    history.jsonl gives the runs and QA decisions. Takes the store's lock."""
    with StoreLock(store.root):
        path = store.catalog_path
        damage = catalog_problem(path)
        moved_to = None
        if path.exists():
            stamp = time.strftime("%Y%m%d-%H%M%S")
            moved_to = path.with_name(f"{path.name}.{'corrupt' if damage else 'old'}-{stamp}")
            os.rename(path, moved_to)
        for suffix in ("-wal", "-shm", "-journal"):  # a log of the old file must never be applied to the new one
            side = Path(f"{path}{suffix}")
            if side.exists():
                os.rename(side, Path(f"{moved_to or path.with_name(path.name + '.old')}{suffix}"))
        report = Rebuilt(moved_to, damage, history=(store.root / HISTORY).exists())
        catalog = Catalog(path)
        try:
            stages: set[str] = set()
            run_ids: set[int] = set()
            with catalog.transaction():  # one commit for all the artifacts
                for stage, key, folder in store.iter_artifacts():
                    manifest = _manifest(folder, stage, key, report.skipped)
                    if manifest is None:
                        continue
                    run_id = manifest.get("run_id")
                    catalog.record_artifact(manifest, run_id if isinstance(run_id, int) else None)
                    report.artifacts += 1
                    stages.add(stage)
                    if isinstance(run_id, int):
                        run_ids.add(run_id)
            report.stages = len(stages)
            report.runs, report.approvals, report.bad_lines = catalog.restore_history()
            known = {r["id"] for r in catalog.runs()}
            report.lost_runs = sorted(run_ids - known)
            catalog.reserve_run_ids(max(run_ids | known, default=0))
        finally:
            catalog.close()
    return report


def _manifest(folder: Path, stage: str, key: str, skipped: list[Problem]) -> dict[str, Any] | None:
    """The artifact's manifest when it holds all a catalog entry needs; otherwise None, and why in `skipped`."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        for name in ("digest", "code_version", "params", "created", "timings", "inputs", "metrics"):
            if name not in manifest:
                raise ValueError(f"no {name!r}")
        if (manifest.get("stage"), manifest.get("key")) != (stage, key):
            raise ValueError(f"it names {manifest.get('stage')}/{manifest.get('key')}")
        float(manifest["timings"]["seconds"])
        float(manifest["created"])
        if not all(isinstance(i["key"], str) and isinstance(i["digest"], str) for i in manifest["inputs"].values()):
            raise ValueError("an input without key or digest")
        if not isinstance(manifest["params"], dict) or not isinstance(manifest["metrics"], dict):
            raise ValueError("params or metrics not a mapping")
        return manifest
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        skipped.append(Problem(folder / MANIFEST, f"unreadable manifest ({exc}): not in the catalog"))
        return None
