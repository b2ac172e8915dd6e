"""The catalog: one SQLite file recording runs, artifacts, lineage, metrics, checks and QA decisions.

Access. A catalog opens read-only (SQLite's `mode=ro`: no lock file, no journal, nothing created, so
`status`, `show`, `lineage` and `report` work on a store they cannot write and change nothing in it) and
takes write access at its first write. A writer uses WAL while it holds the catalog and returns it to a
rollback journal when it closes, so that a catalog at rest is one file a read-only open can read as it
is. A read-only command keeps the stat cache it learns in memory: only a writer saves it.

Damage. A catalog that is not an SQLite file, is shorter than its header says, or that SQLite finds
malformed raises `CatalogCorrupt`: one message naming the file and the command that rebuilds it from the
artifacts' manifests (`facestudio rebuild-catalog`, pipeline/maintenance.py).

History. Every finished run (with its stages and check results) and every QA decision is also appended,
one JSON object a line, to `history.jsonl` beside the catalog: what the manifests cannot tell a rebuild.
"""

from __future__ import annotations

import functools
import getpass
import json
import os
import socket
import sqlite3
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from .errors import UserError
from .states import PRODUCED, RunState, RunStatus
from .store import HISTORY, DiskFull, disk_full_message

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT, dataset TEXT, dataset_path TEXT, command TEXT,
    host TEXT, started REAL, finished REAL, status TEXT);
CREATE TABLE IF NOT EXISTS run_stages (
    run_id INTEGER, stage TEXT, key TEXT, state TEXT, seconds REAL, message TEXT,
    chunks_computed INTEGER, chunks_reused INTEGER, PRIMARY KEY (run_id, stage));
CREATE TABLE IF NOT EXISTS artifacts (
    stage TEXT, key TEXT, digest TEXT, code_version TEXT, params TEXT, created REAL, run_id INTEGER,
    seconds REAL, PRIMARY KEY (stage, key));
CREATE TABLE IF NOT EXISTS edges (
    stage TEXT, key TEXT, input_stage TEXT, input_key TEXT, input_digest TEXT,
    PRIMARY KEY (stage, key, input_stage));
CREATE TABLE IF NOT EXISTS metrics (
    stage TEXT, key TEXT, name TEXT, value REAL, PRIMARY KEY (stage, key, name));
CREATE TABLE IF NOT EXISTS check_results (
    run_id INTEGER, stage TEXT, key TEXT, check_text TEXT, severity TEXT, value REAL, passed INTEGER,
    message TEXT);
CREATE TABLE IF NOT EXISTS approvals (
    id INTEGER PRIMARY KEY AUTOINCREMENT, stage TEXT, key TEXT, decision TEXT, note TEXT,
    reviewer TEXT, at REAL);
CREATE TABLE IF NOT EXISTS filestat (
    path TEXT PRIMARY KEY, size INTEGER, mtime_ns INTEGER, digest TEXT);
"""
TABLES = frozenset({"runs", "run_stages", "artifacts", "edges", "metrics", "check_results", "approvals", "filestat"})
REBUILD_COMMAND = "facestudio rebuild-catalog --store {root}"
BAD_INPUT = "bad input: "  # how a stage that stopped its run with a UserError begins its message

# SQLite's primary result codes (the low byte of an extended code)
_CORRUPT, _NOTADB, _FULL = 11, 26, 13
_CANNOT_WRITE = {3, 8, 10, 13, 14}  # PERM, READONLY, IOERR, FULL, CANTOPEN


class CatalogCorrupt(UserError):
    """The catalog file is damaged; the message names it and the command that rebuilds it."""

    def __init__(self, path: Path, why: str):
        self.path, self.why = path, why
        super().__init__(
            f"the catalog {path} is damaged ({why}). The artifacts in the store are not affected: rebuild the "
            f"catalog from their manifests with `{REBUILD_COMMAND.format(root=path.parent)}` (it moves this file "
            "aside as catalog.sqlite.corrupt-<time>)")


class CatalogNotWritable(UserError):
    """A write to the catalog (or its history) failed: a read-only store, a full disk."""


def header_problem(path: Path) -> str | None:
    """What is wrong with the catalog file as the first 100 bytes of an SQLite file describe it, or None.

    Catches garbage and truncation without reading the whole file. Skipped (None) while a WAL file exists:
    the database file is then behind the log, and its header may be mid-checkpoint."""
    if Path(f"{path}-wal").exists():
        return None
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(100)
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"unreadable: {exc.strerror}"
    if size == 0:
        return "it is empty (0 bytes): truncated"
    if not head.startswith(b"SQLite format 3\x00"):
        return "it is not an SQLite database"
    if len(head) < 100:
        return f"truncated to {size} bytes"
    page_size = int.from_bytes(head[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(head[28:32], "big")
    if pages and head[24:28] == head[92:96] and size < pages * page_size:
        return f"truncated: {size} bytes where its header says {pages * page_size}"
    return None


def catalog_problem(path: Path) -> str | None:
    """A full check of the catalog file (header, SQLite's quick_check, the catalog's tables), or None when it is
    sound or absent. Reads the whole file; opens it read-only."""
    if not path.exists():
        return None
    why = header_problem(path)
    if why:
        return why
    try:
        db = _connect_read_only(path)
        try:
            result = [r[0] for r in db.execute("PRAGMA quick_check(5)")]
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        finally:
            db.close()
    except sqlite3.Error as exc:
        return f"SQLite: {exc}"
    if result != ["ok"]:
        return "SQLite's quick_check: " + "; ".join(result)
    if not TABLES <= tables:
        return "it lacks the tables " + ", ".join(sorted(TABLES - tables))
    return None


def _connect_read_only(path: Path) -> sqlite3.Connection:
    """A read-only connection that creates no file. On a read-only filesystem SQLite cannot open a WAL database
    without its shared-memory file; no writer can be working there, so it is opened as immutable instead."""
    uri = path.resolve().as_uri() + "?mode=ro"
    db = sqlite3.connect(uri, uri=True, timeout=30, isolation_level=None)
    try:
        db.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.OperationalError:
        db.close()
        if os.access(path.parent, os.W_OK):
            raise
        db = sqlite3.connect(uri + "&immutable=1", uri=True, timeout=30, isolation_level=None)
        db.execute("SELECT count(*) FROM sqlite_master").fetchone()
    db.row_factory = sqlite3.Row
    return db


F = TypeVar("F", bound=Callable[..., Any])
C = TypeVar("C", bound=type)


def _catalog_error(path: Path, exc: sqlite3.Error, writing: bool) -> UserError | None:
    """The catalog's UserError for an SQLite error about a damaged file, a full disk or (when writing) a refused
    write; None for any other."""
    code = (getattr(exc, "sqlite_errorcode", 0) or 0) & 0xFF
    if code in (_CORRUPT, _NOTADB):
        return CatalogCorrupt(path, f"SQLite: {exc}")
    if code == _FULL:  # SQLite's own ENOSPC: its journal, WAL or the file itself could not grow
        return DiskFull(disk_full_message(f"writing the catalog {path}", path)
                        + "; the run's last steps may be missing from the catalog")
    if code in _CANNOT_WRITE and writing:
        return CatalogNotWritable(f"cannot write the catalog {path}: {exc}")
    return None


def _guarded(fn: F) -> F:
    """Turn SQLite's errors about a damaged file or a refused write into the catalog's UserErrors."""
    @functools.wraps(fn)
    def wrapper(self: Catalog, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(self, *args, **kwargs)
        except sqlite3.Error as exc:
            error = _catalog_error(self.path, exc, self.writable)
            if error is None:
                raise
            raise error from None
    return wrapper  # type: ignore[return-value]


def _guard_methods(cls: C) -> C:
    """Guard every method of cls (and its constructor) with `_guarded`."""
    for name, value in list(vars(cls).items()):
        if callable(value) and (not name.startswith("__") or name == "__init__"):
            setattr(cls, name, _guarded(value))
    return cls


@_guard_methods
class Catalog:
    """The store's catalog: read-only until the first write, every SQLite error about damage a CatalogCorrupt."""

    def __init__(self, path: Path):
        self.path = path
        self.history_path = path.parent / HISTORY
        self.writable = False
        self.current_run: int | None = None  # the run this process began, if any
        self._stats: dict[str, dict[str, tuple[int, int, str]]] = {}  # folder -> name -> (size, mtime_ns, digest)
        self._pending_stats: list[tuple[str, int, int, str]] = []
        self.db = self._open_read_only()

    def _open_read_only(self) -> sqlite3.Connection:
        if not self.path.exists():  # no catalog yet: an empty one in memory, nothing created on disk
            db = sqlite3.connect(":memory:", isolation_level=None)
            db.row_factory = sqlite3.Row
            db.executescript(SCHEMA)
            return db
        why = header_problem(self.path)
        if why:
            raise CatalogCorrupt(self.path, why)
        db = _connect_read_only(self.path)
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not TABLES <= tables:
            db.close()
            raise CatalogCorrupt(self.path, "it lacks the tables " + ", ".join(sorted(TABLES - tables)))
        return db

    def _write_access(self) -> None:
        """Reopen the catalog read-write (creating it where absent) before the first write."""
        if self.writable:
            return
        if self.path.exists() and (why := header_problem(self.path)):
            raise CatalogCorrupt(self.path, why)
        db: sqlite3.Connection | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(str(self.path), timeout=30, isolation_level=None)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(SCHEMA)
        except OSError as exc:
            raise CatalogNotWritable(f"cannot write the catalog {self.path}: {exc.strerror}") from None
        except sqlite3.Error as exc:
            if db is not None:
                db.close()
            error = _catalog_error(self.path, exc, writing=True)
            if error is None:
                raise
            raise error from None
        self.db.close()
        self.db = db
        self.writable = True
        if not self.history_path.exists():
            self._start_history()

    def close(self) -> None:
        self.flush_stats()
        if self.writable:
            try:  # back to a rollback journal, unless another connection still holds the catalog
                self.db.execute("PRAGMA busy_timeout=200")
                self.db.execute("PRAGMA journal_mode=DELETE")
            except sqlite3.OperationalError:
                pass
        self.db.close()

    # --- stat cache for source digests (a DigestCache) ---
    def lookup(self, path: str, size: int, mtime_ns: int) -> str | None:
        folder, _, name = path.rpartition("/")
        hit = self._folder_stats(folder).get(name)
        return hit[2] if hit and hit[0] == size and hit[1] == mtime_ns else None

    def _folder_stats(self, folder: str) -> dict[str, tuple[int, int, str]]:
        """The remembered files directly in one folder, read with one range query on the primary key when first
        asked for: the table holds every artifact file the store verified (300k at the paper's scale), and a no-op
        run asks for a handful of source files."""
        known = self._stats.get(folder)
        if known is None:
            prefix = folder + "/"
            rows = self.db.execute("SELECT path, size, mtime_ns, digest FROM filestat WHERE path >= ? AND path < ?",
                                   (prefix, folder + "0"))  # "0" follows "/": every path under the folder
            known = {r[0][len(prefix):]: (r[1], r[2], r[3]) for r in rows if "/" not in r[0][len(prefix):]}
            self._stats[folder] = known
        return known

    def remember(self, path: str, size: int, mtime_ns: int, digest: str) -> None:
        self._pending_stats.append((path, size, mtime_ns, digest))
        folder, _, name = path.rpartition("/")
        if folder in self._stats:
            self._stats[folder][name] = (size, mtime_ns, digest)

    def flush_stats(self) -> None:
        """Save the digests learnt since the last flush; a read-only catalog keeps them in memory only."""
        if self._pending_stats and self.writable:
            with self.transaction():
                self.db.executemany("INSERT OR REPLACE INTO filestat VALUES (?,?,?,?)", self._pending_stats)
            self._pending_stats = []

    # --- runs ---
    def transaction(self) -> _Transaction:
        self._write_access()
        return _Transaction(self.db)

    def begin_run(self, dataset: str, dataset_path: str, command: str) -> int:
        self._write_access()
        cur = self.db.execute(
            "INSERT INTO runs (dataset, dataset_path, command, host, started, status) VALUES (?,?,?,?,?,?)",
            (dataset, dataset_path, command, socket.gethostname(), time.time(), RunStatus.RUNNING))
        self.current_run = int(cur.lastrowid)
        return self.current_run

    def end_run(self, run_id: int, status: RunStatus) -> None:
        self._write_access()
        self.db.execute("UPDATE runs SET finished=?, status=? WHERE id=?", (time.time(), status, run_id))
        self._append_history(self._run_record(run_id))

    def record_stage(self, run_id: int, stage: str, key: str | None, state: RunState, seconds: float,
                     message: str = "", chunks_computed: int = 0, chunks_reused: int = 0) -> None:
        self._write_access()
        self.db.execute("INSERT OR REPLACE INTO run_stages VALUES (?,?,?,?,?,?,?,?)",
                        (run_id, stage, key, state, seconds, message, chunks_computed, chunks_reused))

    def record_stop(self, run_id: int, stage: str, key: str | None, message: str, blocked: list[str]) -> None:
        """A run stopped at `stage` (bad input, a full disk): the stage is recorded as failed with the message, the
        stages that depend on it as blocked naming it (end_run then writes the run's history line with them)."""
        with self.transaction():
            self.record_stage(run_id, stage, key, RunState.FAILED, 0.0, message)
            for name in blocked:
                self.record_stage(run_id, name, None, RunState.BLOCKED, 0.0, f"not run: {stage} failed ({message})")

    def record_checks(self, run_id: int, stage: str, key: str, results: list[dict[str, Any]]) -> None:
        with self.transaction():
            self.db.execute("DELETE FROM check_results WHERE run_id=? AND stage=?", (run_id, stage))
            self.db.executemany(
                "INSERT INTO check_results VALUES (?,?,?,?,?,?,?,?)",
                [(run_id, stage, key, r["check"], r["severity"], r["value"], int(r["passed"]), r["message"]) for r in results])

    def record_artifact(self, manifest: dict[str, Any], run_id: int | None) -> None:
        stage, key = manifest["stage"], manifest["key"]
        with self.transaction():
            self.db.execute("INSERT OR REPLACE INTO artifacts VALUES (?,?,?,?,?,?,?,?)", (
                stage, key, manifest["digest"], manifest["code_version"], json.dumps(manifest["params"], sort_keys=True),
                manifest["created"], run_id, manifest["timings"]["seconds"]))
            self.db.execute("DELETE FROM edges WHERE stage=? AND key=?", (stage, key))
            self.db.executemany("INSERT INTO edges VALUES (?,?,?,?,?)", [
                (stage, key, name, inp["key"], inp["digest"]) for name, inp in manifest["inputs"].items()])
            self.db.execute("DELETE FROM metrics WHERE stage=? AND key=?", (stage, key))
            self.db.executemany("INSERT INTO metrics VALUES (?,?,?,?)", [
                (stage, key, name, float(v)) for name, v in manifest["metrics"].items()
                if isinstance(v, (int, float)) and not isinstance(v, bool)])

    def forget_artifact(self, stage: str, key: str) -> None:
        with self.transaction():
            for table in ("artifacts", "edges", "metrics"):
                self.db.execute(f"DELETE FROM {table} WHERE stage=? AND key=?", (stage, key))

    # --- queries ---
    def artifact(self, stage: str, key: str) -> sqlite3.Row | None:
        return self.db.execute("SELECT * FROM artifacts WHERE stage=? AND key=?", (stage, key)).fetchone()

    def artifacts(self) -> list[sqlite3.Row]:
        return list(self.db.execute("SELECT * FROM artifacts ORDER BY created"))

    def runs(self, limit: int | None = None) -> list[sqlite3.Row]:
        sql = "SELECT * FROM runs ORDER BY id DESC" + (f" LIMIT {int(limit)}" if limit else "")
        return list(self.db.execute(sql))

    def run(self, run_id: int) -> sqlite3.Row | None:
        return self.db.execute("SELECT * FROM runs WHERE id=?", (run_id,)).fetchone()

    def run_stages(self, run_id: int) -> list[sqlite3.Row]:
        return list(self.db.execute("SELECT * FROM run_stages WHERE run_id=? ORDER BY rowid", (run_id,)))

    def last_state(self, stage: str, key: str) -> sqlite3.Row | None:
        return self.db.execute(
            "SELECT * FROM run_stages WHERE stage=? AND key=? ORDER BY run_id DESC LIMIT 1", (stage, key)).fetchone()

    def previous_key(self, stage: str, dataset: str, not_key: str) -> str | None:
        """The key this stage had in the latest run of the dataset where it had another key and an artifact."""
        produced = tuple(PRODUCED)
        row = self.db.execute(
            "SELECT rs.key FROM run_stages rs JOIN runs r ON r.id = rs.run_id WHERE rs.stage=? AND r.dataset=? "
            f"AND rs.key IS NOT NULL AND rs.key != ? AND rs.state IN ({','.join('?' * len(produced))}) "
            "ORDER BY rs.run_id DESC LIMIT 1", (stage, dataset, not_key, *produced)).fetchone()
        return row["key"] if row else None

    def check_results(self, run_id: int, stage: str) -> list[dict[str, Any]]:
        rows = self.db.execute("SELECT check_text AS 'check', severity, value, passed, message FROM check_results "
                               "WHERE run_id=? AND stage=? ORDER BY rowid", (run_id, stage))
        return [{**dict(r), "passed": bool(r["passed"])} for r in rows]

    def inputs_of(self, stage: str, key: str) -> list[sqlite3.Row]:
        return list(self.db.execute("SELECT * FROM edges WHERE stage=? AND key=? ORDER BY input_stage", (stage, key)))

    def metrics_of(self, stage: str, key: str) -> dict[str, float]:
        return {r["name"]: r["value"]
                for r in self.db.execute("SELECT name, value FROM metrics WHERE stage=? AND key=?", (stage, key))}

    # --- QA decisions ---
    def record_approval(self, stage: str, key: str, decision: str, note: str) -> None:
        self._write_access()
        cur = self.db.execute("INSERT INTO approvals (stage, key, decision, note, reviewer, at) VALUES (?,?,?,?,?,?)",
                              (stage, key, decision, note, getpass.getuser(), time.time()))
        row = self.db.execute("SELECT * FROM approvals WHERE id=?", (cur.lastrowid,)).fetchone()
        self._append_history({"kind": "approval", "approval": dict(row)})

    def approval(self, stage: str, key: str) -> sqlite3.Row | None:
        return self.db.execute("SELECT * FROM approvals WHERE stage=? AND key=? ORDER BY id DESC LIMIT 1",
                               (stage, key)).fetchone()

    # --- history.jsonl: what a rebuild cannot read from the manifests ---
    def _run_record(self, run_id: int) -> dict[str, Any]:
        run = self.db.execute("SELECT * FROM runs WHERE id=?", (run_id,)).fetchone()
        stages = self.db.execute("SELECT * FROM run_stages WHERE run_id=? ORDER BY rowid", (run_id,))
        checks = self.db.execute("SELECT * FROM check_results WHERE run_id=? ORDER BY rowid", (run_id,))
        return {"kind": "run", "run": dict(run) if run else {"id": run_id},
                "stages": [dict(r) for r in stages], "checks": [dict(r) for r in checks]}

    def _append_history(self, record: dict[str, Any]) -> None:
        line = json.dumps(record, sort_keys=True, default=str) + "\n"
        try:
            with open(self.history_path, "a", encoding="utf-8") as f:
                f.write(line)
        except OSError as exc:
            raise CatalogNotWritable(f"cannot append to {self.history_path}: {exc.strerror}") from None

    def _start_history(self) -> None:
        """A catalog written before history.jsonl existed: its finished runs and its decisions start the file."""
        records = [self._run_record(r["id"]) for r in self.db.execute("SELECT id FROM runs WHERE status != ? ORDER BY id",
                                                                     (RunStatus.RUNNING,)).fetchall()]
        records += [{"kind": "approval", "approval": dict(r)} for r in self.db.execute("SELECT * FROM approvals ORDER BY id")]
        text = "".join(json.dumps(r, sort_keys=True, default=str) + "\n" for r in records)
        try:
            with open(self.history_path, "a", encoding="utf-8") as f:
                f.write(text)
        except OSError as exc:
            raise CatalogNotWritable(f"cannot write {self.history_path}: {exc.strerror}") from None

    def restore_history(self) -> tuple[int, int, int]:
        """Replay history.jsonl into this (new, empty) catalog: the last line for each run wins, approvals keep
        their ids. Returns (runs, approvals, unreadable lines)."""
        runs: dict[int, dict[str, Any]] = {}
        approvals: dict[int, dict[str, Any]] = {}
        bad = 0
        for record in _read_history(self.history_path):
            if record is None:
                bad += 1
            elif record.get("kind") == "run" and isinstance(record.get("run", {}).get("id"), int):
                runs[record["run"]["id"]] = record
            elif record.get("kind") == "approval" and isinstance(record.get("approval", {}).get("id"), int):
                approvals[record["approval"]["id"]] = record["approval"]
        run_cols = ("id", "dataset", "dataset_path", "command", "host", "started", "finished", "status")
        stage_cols = ("run_id", "stage", "key", "state", "seconds", "message", "chunks_computed", "chunks_reused")
        check_cols = ("run_id", "stage", "key", "check_text", "severity", "value", "passed", "message")
        approval_cols = ("id", "stage", "key", "decision", "note", "reviewer", "at")
        with self.transaction():
            for run_id, record in sorted(runs.items()):
                self.db.execute(f"INSERT OR REPLACE INTO runs VALUES ({','.join('?' * 8)})",
                                tuple(record["run"].get(c) for c in run_cols))
                self.db.execute("DELETE FROM run_stages WHERE run_id=?", (run_id,))
                self.db.executemany(f"INSERT INTO run_stages VALUES ({','.join('?' * 8)})",
                                    [tuple(s.get(c) for c in stage_cols) for s in record.get("stages", [])])
                self.db.execute("DELETE FROM check_results WHERE run_id=?", (run_id,))
                self.db.executemany(f"INSERT INTO check_results VALUES ({','.join('?' * 8)})",
                                    [tuple(c.get(k) for k in check_cols) for c in record.get("checks", [])])
            self.db.executemany(f"INSERT OR REPLACE INTO approvals VALUES ({','.join('?' * 7)})",
                                [tuple(a.get(c) for c in approval_cols) for _, a in sorted(approvals.items())])
        return len(runs), len(approvals), bad

    def reserve_run_ids(self, at_least: int) -> None:
        """Make new runs take ids above `at_least` (the run ids the artifacts' manifests name)."""
        with self.transaction():
            row = self.db.execute("SELECT seq FROM sqlite_sequence WHERE name='runs'").fetchone()
            if row is None:
                self.db.execute("INSERT INTO sqlite_sequence (name, seq) VALUES ('runs', ?)", (at_least,))
            elif row["seq"] < at_least:
                self.db.execute("UPDATE sqlite_sequence SET seq=? WHERE name='runs'", (at_least,))


def _read_history(path: Path) -> Iterator[dict[str, Any] | None]:
    """Each line of history.jsonl as a dict, or None for a line that is not one (a write cut short)."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        return
    for line in lines:
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            yield None
            continue
        yield record if isinstance(record, dict) else None


class _Transaction:
    def __init__(self, db: sqlite3.Connection):
        self.db = db
        self.nested = False

    def __enter__(self) -> None:
        self.nested = self.db.in_transaction
        if not self.nested:
            self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if not self.nested:
            self.db.execute("ROLLBACK" if exc_type else "COMMIT")
