"""A real Dask cluster: `dask scheduler` and two `dask worker` processes on the loopback address run the tiny
preset's fan-out stages (landmarks, track, texture) through `facestudio run --executor dask --scheduler ADDRESS`, and
make the artifacts of the local run, digest for digest."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import REPO, TinyRun, facestudio

FAN_OUT = ("landmarks", "track", "texture")


def _dask(*args: str, log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_" + args[0], *args[1:]], cwd=REPO, env=env,
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[str]:
    """A scheduler and two single-threaded workers, each its own process; yields the scheduler's address."""
    pytest.importorskip("distributed")
    from distributed import Client

    address_file = tmp_path / "scheduler.json"
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                   str(address_file), log=tmp_path / "scheduler.log")]
    try:
        deadline = time.monotonic() + 60
        while not address_file.exists():
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp_path / "scheduler.log").read_text()
            time.sleep(0.2)
        address = json.loads(address_file.read_text())["address"]
        for n in range(2):
            procs.append(_dask("worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                               "--local-directory", str(tmp_path / f"worker{n}"), log=tmp_path / f"worker{n}.log"))
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        yield address
        with Client(address, timeout=60) as client:
            client.shutdown()  # scheduler and workers at once: quicker than a SIGTERM to each (8 s)
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.mark.slow
def test_a_dask_cluster_of_two_workers_makes_the_local_runs_artifacts(tiny_copy: TinyRun, cluster: str):
    from distributed import Client

    proc = facestudio("run", "--dataset", "datasets/tiny.yaml", "--store", str(tiny_copy.store), "--force", *FAN_OUT,
                      "--executor", "dask", "--scheduler", cluster, "--json", timeout=900)
    summary = json.loads(proc.stdout)
    assert summary["ok"], proc.stdout
    local = tiny_copy.summary["stages"]
    for stage in FAN_OUT:
        ran = summary["stages"][stage]
        assert ran["state"] == "ran" and ran["chunks_reused"] == 0, ran
        assert ran["chunks_computed"] == local[stage]["chunks_computed"] > 1, (ran, local[stage])
        assert (ran["key"], ran["digest"]) == (local[stage]["key"], local[stage]["digest"]), stage
    # every chunk ran on the cluster's workers, and both of them took some
    with Client(cluster, timeout=60) as client:
        executed = client.run(lambda dask_worker: dask_worker.state.executed_count)
    assert len(executed) == 2 and min(executed.values()) > 0, executed
    assert sum(executed.values()) == sum(local[stage]["chunks_computed"] for stage in FAN_OUT), executed
