"""Shared fixtures: a toy project on disk and a way to call the real `facestudio` command."""

from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
# Two pytest-xdist workers share the cores: torch's OpenMP threads sleep at once rather than spin (stages.learning)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
SHARED = REPO.parent / "shared" / "datasets"

TOY_DAG = {
    "pythonpath": ["."],
    "stages": {
        "ingest": {"run": "toystages.ingest:run", "sources": {"data": {"include": ["takes/**"]}}, "params": {"scale": 1}},
        "square": {"run": "toystages.square:run", "inputs": ["ingest"], "fan_out": {"item": "number", "chunk_size": 2},
                   "params": {"power": 2}},
        "summary": {"run": "toystages.summary:run", "inputs": ["square"], "params": {"divisor": 10},
                    "checks": [{"check": "rounded > 0", "severity": "error"}]},
        "final": {"run": "toystages.final:run", "inputs": ["summary"]},
        "side": {"run": "toystages.side:run", "inputs": ["ingest"]},
    },
}


def shared_dataset(name: str) -> Path:
    """A folder of ../shared/datasets; skip where absent, but fail under CI, which must have it."""
    path = SHARED / name
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{path} is missing: CI must run beside ../shared/datasets")
        pytest.skip(f"{path} not present (the shared datasets sit beside the checkout)")
    return path


def ict_landmarks(root: Path) -> list[int]:
    """ICT-FaceKit's 68 Multi-PIE landmark vertex ids, as its upstream README lists them."""
    readme = (root / "README.upstream.md").read_text()
    block = re.search(r"Multi-PIE 68 point facial landmarks indices:\s*\n\s*\n\s*([\d, ]+)", readme).group(1)
    return [int(x) for x in block.split(",")]


@dataclass
class ToyProject:
    root: Path
    log: Path = field(init=False)

    def __post_init__(self) -> None:
        self.log = self.root / "executions.log"

    @property
    def spec(self) -> Path:
        return self.root / "toy.yaml"

    @property
    def store(self) -> Path:
        return self.root / "store"

    def fs(self, *args: str, check: bool = True, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
        full_env = {**os.environ, "TOY_LOG": str(self.log), "PYTHONUNBUFFERED": "1", **(env or {})}
        proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=self.root, env=full_env,
                              capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise AssertionError(f"facestudio {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
        return proc

    def run(self, *extra: str, check: bool = True) -> dict:
        proc = self.fs("run", "--dataset", str(self.spec), "--store", str(self.store), "--json", *extra, check=check)
        return json.loads(proc.stdout)

    def status(self) -> dict:
        proc = self.fs("status", "--dataset", str(self.spec), "--store", str(self.store), "--json")
        return {k: v["state"] for k, v in json.loads(proc.stdout)["stages"].items()}

    def executions(self) -> list[str]:
        lines = self.log.read_text().splitlines() if self.log.exists() else []
        self.log.unlink(missing_ok=True)
        return lines

    def write_dag(self, dag: dict) -> None:
        (self.root / "dag.yaml").write_text(yaml.safe_dump(dag, sort_keys=False))

    def write_spec(self, spec: dict) -> None:
        self.spec.write_text(yaml.safe_dump(spec, sort_keys=False))

    def set_number(self, take: str, n: int, value: int) -> None:
        path = self.root / "data" / "takes" / take / f"{n}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{value}\n")


def ran(summary: dict) -> set[str]:
    return {name for name, s in summary["stages"].items() if s["state"] == "ran"}


def digests(summary: dict) -> dict[str, str]:
    return {name: s["digest"] for name, s in summary["stages"].items()}


@pytest.fixture
def toy(tmp_path: Path) -> ToyProject:
    project = ToyProject(tmp_path / "project")
    project.root.mkdir()
    shutil.copytree(REPO / "tests" / "toystages", project.root / "toystages")
    for n in range(1, 6):
        project.set_number("a", n, n)
        project.set_number("b", n, 10 * n)
    project.write_dag(TOY_DAG)
    project.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}})
    return project


def tiny_variant(path: Path, edit: Callable[[dict], None]) -> Path:
    """The tiny preset's spec with `edit` applied to its document, written to path (its dag named by absolute path,
    so that the spec runs from anywhere)."""
    doc = yaml.safe_load((REPO / "datasets" / "tiny.yaml").read_text())
    doc["dag"] = str(REPO / "dag.yaml")
    edit(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def facestudio(*args: str, cwd: Path = REPO, check: bool = True, timeout: float = 900) -> subprocess.CompletedProcess:
    """The real command line, as a technician runs it."""
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if check and proc.returncode != 0:
        raise AssertionError(f"facestudio {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


@dataclass
class TinyRun:
    store: Path
    summary: dict

    def artifact(self, stage: str) -> Path:
        return self.store / stage / self.summary["stages"][stage]["key"]


def _store_snapshot(root: Path) -> dict[str, object]:
    """Every file of a store with its size and mtime (the catalog's among them: a command that only reads writes
    nothing, not even its stat cache), and the catalog's runs."""
    files = {p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")
             if p.is_file() and not p.name.startswith("lock")}
    with sqlite3.connect(root / "catalog.sqlite") as db:
        files["catalog runs"] = db.execute("SELECT count(*) FROM runs").fetchone()[0]
    return files


def _run_tiny(folder: Path) -> TinyRun:
    """The tiny preset into folder/store, or the run already there (summary.json is written last)."""
    summary = folder / "summary.json"
    if not summary.exists():
        store = folder / "store"
        shutil.rmtree(store, ignore_errors=True)  # a run that did not finish
        proc = facestudio("run", "--dataset", "datasets/tiny.yaml", "--store", str(store), "--json")
        assert json.loads(proc.stdout)["ok"], proc.stdout
        summary.write_text(proc.stdout)
    return TinyRun(folder / "store", json.loads(summary.read_text()))


@pytest.fixture(scope="session")
def tiny(tmp_path_factory, worker_id: str) -> TinyRun:
    """The tiny synthetic preset, every stage, run once; tests share its store and only read it.

    Under pytest-xdist the workers share one run: the first to need it runs it under a file lock in their common
    temporary folder, the others wait for it there. A test that runs a command on a store (a changed spec, a report,
    an export) takes `tiny_copy`. At the end of the session the shared store must be as the run left it, file for file.
    """
    if worker_id == "master":
        run = _run_tiny(tmp_path_factory.mktemp("tiny"))
    else:
        from filelock import FileLock

        shared = tmp_path_factory.getbasetemp().parent / "tiny"
        shared.mkdir(exist_ok=True)
        with FileLock(str(shared / "lock")):
            run = _run_tiny(shared)
    store = run.store
    before = _store_snapshot(store)
    yield run
    after = _store_snapshot(store)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"a test wrote into the shared tiny store (use tiny_copy): {changed[:10]}"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The order in which make test's workers (pytest-xdist, a file at a time, `--no-loadscope-reorder`) take the
    files: first one file that needs the tiny run and holds a slow test, so that one worker starts the tiny run at
    once; then the files that do without it, while it runs; then the other files that need it. Within each group the
    files with slow tests come first, so the longest work does not start last."""
    uses_tiny = {item.path for item in items if "tiny" in getattr(item, "fixturenames", ())}
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    first = next((item.path for item in items if item.path in uses_tiny and item.path in slow), None)
    items.sort(key=lambda item: (item.path != first, item.path in uses_tiny, item.path not in slow))  # stable: by file


@pytest.fixture
def tiny_copy(tiny: TinyRun, tmp_path: Path) -> TinyRun:
    """A private copy of the tiny store, for a test that runs commands on it."""
    store = tmp_path / "tiny-store"
    shutil.copytree(tiny.store, store, symlinks=True)
    return TinyRun(store, tiny.summary)
