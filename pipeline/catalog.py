"""The catalog: one SQLite file recording runs, artifacts, lineage, metrics, checks and QA decisions."""

from __future__ import annotations

import getpass
import json
import socket
import sqlite3
import time
from pathlib import Path
from typing import Any

from .states import PRODUCED, RunState, RunStatus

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


class Catalog:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.db = sqlite3.connect(str(path), timeout=30, isolation_level=None)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.executescript(SCHEMA)
        self._stats: dict[str, tuple[int, int, str]] | None = None
        self._pending_stats: list[tuple[str, int, int, str]] = []

    def close(self) -> None:
        self.flush_stats()
        self.db.close()

    # --- stat cache for source digests (a DigestCache) ---
    def lookup(self, path: str, size: int, mtime_ns: int) -> str | None:
        if self._stats is None:
            self._stats = {r[0]: (r[1], r[2], r[3]) for r in self.db.execute("SELECT path, size, mtime_ns, digest FROM filestat")}
        hit = self._stats.get(path)
        return hit[2] if hit and hit[0] == size and hit[1] == mtime_ns else None

    def remember(self, path: str, size: int, mtime_ns: int, digest: str) -> None:
        self._pending_stats.append((path, size, mtime_ns, digest))
        if self._stats is not None:
            self._stats[path] = (size, mtime_ns, digest)

    def flush_stats(self) -> None:
        if self._pending_stats:
            with self.transaction():
                self.db.executemany("INSERT OR REPLACE INTO filestat VALUES (?,?,?,?)", self._pending_stats)
            self._pending_stats = []

    # --- runs ---
    def transaction(self) -> _Transaction:
        return _Transaction(self.db)

    def begin_run(self, dataset: str, dataset_path: str, command: str) -> int:
        cur = self.db.execute(
            "INSERT INTO runs (dataset, dataset_path, command, host, started, status) VALUES (?,?,?,?,?,?)",
            (dataset, dataset_path, command, socket.gethostname(), time.time(), RunStatus.RUNNING))
        return int(cur.lastrowid)

    def end_run(self, run_id: int, status: RunStatus) -> None:
        self.db.execute("UPDATE runs SET finished=?, status=? WHERE id=?", (time.time(), status, run_id))

    def record_stage(self, run_id: int, stage: str, key: str | None, state: RunState, seconds: float,
                     message: str = "", chunks_computed: int = 0, chunks_reused: int = 0) -> None:
        self.db.execute("INSERT OR REPLACE INTO run_stages VALUES (?,?,?,?,?,?,?,?)",
                        (run_id, stage, key, state, seconds, message, chunks_computed, chunks_reused))

    def record_checks(self, run_id: int, stage: str, key: str, results: list[dict[str, Any]]) -> None:
        with self.transaction():
            self.db.execute("DELETE FROM check_results WHERE run_id=? AND stage=?", (run_id, stage))
            self.db.executemany(
                "INSERT INTO check_results VALUES (?,?,?,?,?,?,?,?)",
                [(run_id, stage, key, r["check"], r["severity"], r["value"], int(r["passed"]), r["message"]) for r in results])

    def record_artifact(self, manifest: dict[str, Any], run_id: int) -> None:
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
        self.db.execute("INSERT INTO approvals (stage, key, decision, note, reviewer, at) VALUES (?,?,?,?,?,?)",
                        (stage, key, decision, note, getpass.getuser(), time.time()))

    def approval(self, stage: str, key: str) -> sqlite3.Row | None:
        return self.db.execute("SELECT * FROM approvals WHERE stage=? AND key=? ORDER BY id DESC LIMIT 1",
                               (stage, key)).fetchone()


class _Transaction:
    def __init__(self, db: sqlite3.Connection):
        self.db = db

    def __enter__(self) -> None:
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        self.db.execute("ROLLBACK" if exc_type else "COMMIT")
