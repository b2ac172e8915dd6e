"""Executors run the chunks of a fan-out stage: inline, in a local process pool, or on Dask distributed.

Every executor calls the same `execute_chunk`, which writes a chunk into the store's tmp folder and
publishes it by rename, so results are identical whichever runs them: a chunk computes with
CHUNK_BLAS_THREADS threads in BLAS and OpenMP whatever the process it runs in (a Dask worker's nanny sets
OMP_NUM_THREADS=1, the local pool's workers start with one thread a core, and a sum split over more
threads changes the last bits: track's chunks differed at 1e-15). Dask workers must see the store (a
shared filesystem when the cluster spans machines).
"""

from __future__ import annotations

import importlib
import json
import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from threadpoolctl import threadpool_limits

from .context import InputArtifact, Item, Progress, StageContext
from .dag import ensure_pythonpath
from .sources import SourceSet
from .store import CHUNK_META, LOG, ArtifactLogHandler, disk_full_cause, hash_tree

CHUNK_BLAS_THREADS = 1  # part of the chunk and fan-out stage keys (pipeline.keys): other counts give other bits


@dataclass(frozen=True)
class ChunkTask:
    stage: str
    module: str
    function: str
    params: dict[str, Any]
    inputs: dict[str, tuple[str, str, str]]  # name -> (key, digest, path)
    sources: dict[str, tuple[str | None, dict[str, str]]]
    items: tuple[tuple[str, str], ...]
    key: str
    tmp_root: str
    final_dir: str
    pythonpath: tuple[str, ...]


def load_function(module: str, function: str, pythonpath: Iterable[str] = ()) -> Callable[..., Any]:
    ensure_pythonpath(list(pythonpath))
    return getattr(importlib.import_module(module), function)


def chunk_logger(name: str, path: Path) -> tuple[logging.Logger, logging.Handler]:
    log = logging.getLogger(f"facestudio.chunk.{name}.{os.getpid()}")
    log.setLevel(logging.INFO)
    log.propagate = False
    handler = ArtifactLogHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    return log, handler


def read_chunk_meta(path: Path) -> dict[str, Any]:
    return json.loads((path / CHUNK_META).read_text())


def execute_chunk(task: ChunkTask) -> dict[str, Any]:
    """Compute one chunk into a fresh tmp folder and publish it; returns its metadata."""
    final = Path(task.final_dir)
    if (final / CHUNK_META).exists():
        return read_chunk_meta(final)
    fn = load_function(task.module, task.function, task.pythonpath)
    Path(task.tmp_root).mkdir(parents=True, exist_ok=True)
    tmp = Path(task.tmp_root) / f"chunk-{task.stage}-{task.key}-{os.getpid()}-{time.monotonic_ns()}"
    tmp.mkdir()
    log, handler = chunk_logger(task.stage, tmp / LOG)
    try:
        ctx = StageContext(
            stage=task.stage, params=dict(task.params),
            inputs={n: InputArtifact(n, k, d, Path(p)) for n, (k, d, p) in task.inputs.items()},
            sources={n: SourceSet(n, Path(r) if r else None, f) for n, (r, f) in task.sources.items()},
            out_dir=tmp, log=log, progress=Progress(), items=[Item(i, d) for i, d in task.items])
        started = time.perf_counter()
        import numpy  # noqa: F401  (threadpoolctl limits the BLAS libraries loaded when it is entered, and the
        import scipy.linalg  # noqa: F401  stages import numpy and scipy, each with its own OpenBLAS, in run_chunk)

        with threadpool_limits(limits=CHUNK_BLAS_THREADS):
            fn(ctx, ctx.items)
        seconds = time.perf_counter() - started
        meta = {"key": task.key, "items": [list(i) for i in task.items], "metrics": ctx.metrics,
                "seconds": seconds, "files": {}}
        handler.close()
        meta["files"] = hash_tree(tmp)
        (tmp / CHUNK_META).write_text(json.dumps(meta, sort_keys=True))
    except BaseException:
        handler.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        log.removeHandler(handler)
    final.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(tmp, final)
    except OSError:
        if not (final / CHUNK_META).exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another worker published the same chunk first
    return meta


DISK_FULL_RESULT = "disk full"  # a Dask chunk's answer in place of its metadata: [errno, strerror, filename]


def execute_chunk_on_dask(task: ChunkTask) -> dict[str, Any]:
    """execute_chunk, with a full disk returned rather than raised: a raising task makes every Dask worker log
    "Compute Failed" with its traceback, and a full disk is to be one message (DaskExecutor raises it again)."""
    try:
        return execute_chunk(task)
    except OSError as exc:
        cause = disk_full_cause(exc)
        if cause is None:
            raise
        return {DISK_FULL_RESULT: [cause.errno, cause.strerror, cause.filename]}


Done = Callable[[dict[str, Any]], None]


class Executor(Protocol):
    name: str

    def run(self, tasks: list[ChunkTask], on_done: Done) -> None: ...

    def close(self) -> None: ...


class InlineExecutor:
    """Chunks one after another in this process (`--workers 1`)."""

    name = "inline"

    def run(self, tasks: list[ChunkTask], on_done: Done) -> None:
        for task in tasks:
            on_done(execute_chunk(task))

    def close(self) -> None:
        pass


class LocalExecutor:
    """A pool of local worker processes."""

    name = "local"

    def __init__(self, workers: int):
        self.workers = workers
        self.pool: ProcessPoolExecutor | None = None

    def run(self, tasks: list[ChunkTask], on_done: Done) -> None:
        if self.pool is None:
            # forkserver, not fork: a worker forked from the engine inherits the locks of threads it does not
            # inherit (OpenCV's and the BLAS pools, used by the stages that ran in the engine's process), and
            # the first parallel OpenCV call in the worker then waits on them forever
            self.pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("forkserver"))
        # Keep a bounded window in flight so a failure stops the stage quickly.
        pending, queue = set(), list(reversed(tasks))
        try:
            while queue or pending:
                while queue and len(pending) < 4 * self.workers:
                    pending.add(self.pool.submit(execute_chunk, queue.pop()))
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    on_done(fut.result())
        except BaseException:
            # the chunks still running belong to a failed stage: stop them now rather than wait (minutes for a
            # take's textures); the next stage gets a fresh pool
            processes = getattr(self.pool, "_processes", None) or {}  # ProcessPoolExecutor's own, by pid
            for process in list(processes.values()):
                process.terminate()
            for process in list(processes.values()):
                process.join(timeout=10)  # gone before the runner removes what they left in tmp/
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None
            raise

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None


class DaskExecutor:
    """Dask distributed: an existing scheduler (`--scheduler ADDRESS`) or a LocalCluster it starts."""

    name = "dask"

    def __init__(self, workers: int, scheduler: str | None = None):
        from distributed import Client, LocalCluster

        if scheduler:
            self.cluster = None
            self.client = Client(scheduler)
        else:
            from .dask_quiet import QuietShutdown

            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
            self.client.register_plugin(QuietShutdown())

    def run(self, tasks: list[ChunkTask], on_done: Done) -> None:
        from distributed import as_completed

        futures = self.client.map(execute_chunk_on_dask, tasks, pure=False)
        try:
            for fut in as_completed(futures):
                meta = fut.result()
                if DISK_FULL_RESULT in meta:
                    raise OSError(*meta[DISK_FULL_RESULT])
                on_done(meta)
        except BaseException as exc:
            self.client.cancel(futures)
            if not isinstance(exc, KeyboardInterrupt):  # Ctrl-C or a kill stops the run now
                self._wait_stopped({f.key for f in futures})
            raise

    def _wait_stopped(self, keys: set[str], timeout_s: float = 120.0) -> None:
        """Until none of `keys` occupies a worker's thread, or timeout_s. A cancelled task that had started runs to its
        end (Dask cannot stop a thread), and what it writes under the store's tmp/ must be over before the runner
        removes that folder and records the failure: on a full disk, a chunk still writing made the catalog's write
        fail in place of the one message naming the chunk's file."""
        def running(dask_worker, keys: frozenset = frozenset(keys)) -> int:
            return sum(ts.key in keys for ts in dask_worker.state.all_running_tasks)

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if not sum(self.client.run(running).values()):
                    return
            except Exception:  # a worker or the scheduler gone: nothing of this run is left to wait for
                return
            time.sleep(0.2)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_executor(kind: str, workers: int, scheduler: str | None) -> Executor:
    if kind == "dask":
        return DaskExecutor(workers, scheduler)
    if workers <= 1:
        return InlineExecutor()
    return LocalExecutor(workers)
