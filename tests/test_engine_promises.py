"""Promises of docs/engine.md that no other test held the engine to: the stat cache, the lock's owner checks,
optional checks and an existing Dask scheduler. Toy stages only; each test takes a few seconds."""

from __future__ import annotations

import builtins
import copy
import io
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from conftest import TOY_DAG, ToyProject, digests, ran


@pytest.fixture
def in_process():
    """For a test that runs the engine (or a Dask worker) in this process: the toy's stage package and the
    pythonpath its dag.yaml adds are undone afterwards, so no later test imports this test's copy."""
    path = list(sys.path)
    saved = {name: sys.modules.pop(name) for name in list(sys.modules) if name.split(".")[0] == "toystages"}
    yield
    sys.path[:] = path
    for name in [n for n in sys.modules if n.split(".")[0] == "toystages"]:
        del sys.modules[name]
    sys.modules.update(saved)


def _reads_under(folder: Path, monkeypatch) -> list[str]:
    """Every file under folder opened from now on in this process (open, io.open, os.open), as relative paths."""
    opened: list[str] = []
    real_open, real_os_open = builtins.open, os.open

    def note(file) -> None:
        if isinstance(file, (str, os.PathLike)):
            path = Path(os.fsdecode(file)).resolve()
            if path.is_relative_to(folder):
                opened.append(path.relative_to(folder).as_posix())

    def counting_open(file, *args, **kwargs):
        note(file)
        return real_open(file, *args, **kwargs)

    def counting_os_open(file, *args, **kwargs):
        note(file)
        return real_os_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", counting_open)
    monkeypatch.setattr(io, "open", counting_open)  # pathlib's read_text / read_bytes
    monkeypatch.setattr(os, "open", counting_os_open)
    return opened


def _engine_run(toy: ToyProject) -> dict:
    """One `facestudio run` of the toy, in this process: plan (as status does), then run, inline."""
    from pipeline.executors import InlineExecutor
    from pipeline.runner import Engine, run_summary
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore

    with Engine(load_dataset(toy.spec), ArtifactStore(toy.store)) as engine:
        engine.plan()
        run_id, states = engine.run(executor=InlineExecutor())
    return run_summary(run_id, states)


def test_a_no_op_run_does_not_re_read_the_recording(toy, monkeypatch, in_process):
    """The stat cache (path, size, mtime_ns): a no-op status + run opens none of the 10 source files; a file
    touched (same bytes, new mtime) is read once, the others not at all; and a file changed behind the cache's back
    (same size, its mtime put back) is not read, which shows where its digest comes from."""
    first = toy.run()
    data = (toy.root / "data").resolve()
    reads = _reads_under(data, monkeypatch)
    noop = _engine_run(toy)
    assert ran(noop) == set() and noop["ok"]
    assert reads == []  # every source digest from the stat cache
    assert digests(noop) == digests(first)

    three = data / "takes" / "a" / "3.txt"
    st = three.stat()
    os.utime(three, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))  # touched: same content, a newer mtime
    touched = _engine_run(toy)
    assert reads == ["takes/a/3.txt"]  # re-hashed once (plan and run share the engine's digests), nothing else read
    assert ran(touched) == set() and digests(touched) == digests(first)  # the same bytes: nothing reruns
    monkeypatch.undo()

    st = three.stat()
    three.write_text("7\n")  # same size as "3\n", and the mtime put back: the cache cannot see it, by design
    os.utime(three, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert toy.status()["ingest"] == "cached"  # the status process did not read the file: it would have seen the 7
    os.utime(three, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert toy.status()["ingest"] == "stale"  # a new mtime: re-hashed, and the change is found


def _write_lock(toy: ToyProject, host: str, pid: int, started: float) -> Path:
    toy.store.mkdir(parents=True, exist_ok=True)
    lock = toy.store / "lock"
    lock.write_text(json.dumps({"host": host, "pid": pid, "started": started, "command": "facestudio run (earlier)"}))
    return lock


def test_a_lock_whose_pid_was_reused_is_stale(toy):
    """The pid in the lock is alive, but its process started after the lock was taken: another program got the
    number, so the lock's owner is dead. The same pid with a lock taken after that process started is a live owner."""
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])  # a live process, started now
    try:
        born = psutil.Process(other.pid).create_time()
        taken = born - 120  # the lock was taken two minutes before that process started: its owner had that pid
        lock = _write_lock(toy, socket.gethostname(), other.pid, taken)
        proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
        said = " ".join(proc.stderr.split())
        assert proc.returncode == 2 and "stale lock" in said and f"pid {other.pid}" in said, said
        assert f"facestudio unlock --store {toy.store}" in said
        assert "Traceback" not in proc.stderr

        _write_lock(toy, socket.gethostname(), other.pid, born + 0.5)  # taken by that very process: alive
        live = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
        assert live.returncode == 2 and f"locked by pid {other.pid}" in live.stderr and "stale" not in live.stderr
        refused = toy.fs("unlock", "--store", str(toy.store), check=False)
        assert refused.returncode == 2 and "still running" in refused.stderr and lock.exists()

        _write_lock(toy, socket.gethostname(), other.pid, taken)
        toy.fs("unlock", "--store", str(toy.store))  # a reused pid: unlock needs no --force
        assert not lock.exists()
        assert other.poll() is None  # unlock never touches the process that now has the pid
    finally:
        other.kill()
        other.wait()
    assert toy.run()["ok"]


def test_a_lock_from_another_host_needs_force(toy):
    """A lock taken on another host cannot be checked from here, even where its pid exists here (this test's own):
    a run is refused naming that host, `unlock` refuses without --force and names it, `unlock --force` clears it."""
    lock = _write_lock(toy, "render-node-7.studio", os.getpid(), time.time() - 3600)
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    said = " ".join(proc.stderr.split())
    assert proc.returncode == 2 and f"locked by pid {os.getpid()} on render-node-7.studio" in said, said
    assert "stale" not in said
    refused = toy.fs("unlock", "--store", str(toy.store), check=False)
    said = " ".join(refused.stderr.split())
    assert refused.returncode == 2 and "belongs to another host" in said and "render-node-7.studio" in said, said
    assert f"facestudio unlock --store {toy.store.resolve()} --force" in said
    assert lock.exists()
    toy.fs("unlock", "--store", str(toy.store), "--force")
    assert not lock.exists()
    assert toy.run()["ok"]


def test_optional_checks_skip_only_a_metric_that_is_not_recorded(toy):
    """`optional: true` passes a check whose metric the stage did not record (marked skipped); the same check without
    it fails and blocks; an optional check on a recorded metric is evaluated as any other. Checks are re-evaluated on
    the cached artifact each time (not part of the key)."""
    def with_checks(*checks: dict) -> dict:
        dag = copy.deepcopy(TOY_DAG)
        dag["stages"]["summary"]["checks"] = list(checks)
        toy.write_dag(dag)
        return toy.run(check=False)

    skipped = with_checks({"check": "truth_error < 1", "severity": "error", "optional": True})
    assert skipped["ok"] and skipped["stages"]["final"]["state"] == "ran"
    [result] = skipped["stages"]["summary"]["checks"]
    assert result["passed"] is True and result["value"] is None
    assert result["message"] == "truth_error < 1: skipped, 'truth_error' is not recorded for this dataset"

    required = with_checks({"check": "truth_error < 1", "severity": "error"})
    assert ran(required) == set()  # the same artifacts: checks are not part of any key
    assert required["stages"]["summary"]["state"] == "check_failed" and not required["ok"]
    assert "metric 'truth_error' was not recorded" in required["stages"]["summary"]["message"]
    assert required["stages"]["final"]["state"] == "blocked"

    recorded = with_checks({"check": "rounded > 10000", "severity": "error", "optional": True})  # rounded is 5550
    assert recorded["stages"]["summary"]["state"] == "check_failed"
    assert recorded["stages"]["summary"]["checks"][0]["message"] == "rounded > 10000: FAILED with rounded = 5550"
    compared = with_checks({"check": "rounded < truth_rounded", "severity": "error", "optional": True})
    assert compared["ok"] and "skipped, 'truth_rounded' is not recorded" in compared["stages"]["summary"]["checks"][0]["message"]


def test_an_existing_dask_scheduler_runs_the_chunks(toy, tmp_path, monkeypatch, in_process):
    """`--executor dask --scheduler ADDRESS` sends the chunks to that scheduler's workers: here one worker thread in
    this process, whose chunks write to their own execution log; the run's own process computes none of them, and the
    digests are those of an inline run."""
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    worker_log = tmp_path / "worker-executions.log"
    monkeypatch.setenv("TOY_LOG", str(worker_log))  # what the chunks see where this process's worker runs them
    inline = ToyProject(toy.root)
    local = json.loads(inline.fs("run", "--dataset", str(toy.spec), "--store", str(tmp_path / "inline"), "--workers", "1",
                                 "--json").stdout)
    toy.executions()
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:  # tcp, not inproc: the run is another process
        proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), "--executor", "dask",
                      "--scheduler", cluster.scheduler_address, "--json", timeout=120)
        assert len(cluster.scheduler.workers) == 1  # still the one worker: the run started no cluster of its own
    summary = json.loads(proc.stdout)
    assert summary["ok"] and summary["stages"]["square"]["chunks_computed"] == 6
    assert digests(summary) == digests(local)
    here = toy.executions()  # the run's process: the stages themselves, no chunk
    assert sorted(here) == ["final", "ingest", "side", "square", "summary"]
    chunks = worker_log.read_text().splitlines()
    assert len(chunks) == 6 and all(line.startswith("square.chunk takes/") for line in chunks), chunks


def test_an_unusable_scheduler_address_is_one_clear_error(toy):
    """An address distributed cannot use (an in-process one, from another process) is exit 2 and one message."""
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), "--executor", "dask",
                  "--scheduler", "inproc://nowhere", check=False, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "cannot reach the Dask scheduler inproc://nowhere" in proc.stderr
    assert "Traceback" not in proc.stderr
