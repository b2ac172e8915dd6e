"""The engine's benchmarks on a 10-stage toy DAG with one 1,000-chunk fan-out stage.

Knob (environment): FACESTUDIO_BENCH_CHUNKS, the fan-out stage's chunk count (default 1000, at least 8: the
touched source is number 7; the smoke test in tests/test_bench.py runs 100).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from .benchmarks import Result, benchmark
from .executors import make_executor
from .runner import Engine
from .spec import load_dataset
from .states import RunState
from .store import ArtifactStore

CHUNKS = 1000
CHAIN = 8


def bench_chunks() -> int:
    """The fan-out stage's chunk count: FACESTUDIO_BENCH_CHUNKS, default CHUNKS."""
    chunks = int(os.environ.get("FACESTUDIO_BENCH_CHUNKS", CHUNKS))
    if chunks < 8:
        raise ValueError(f"FACESTUDIO_BENCH_CHUNKS={chunks}: at least 8 (the touched source is number 7)")
    return chunks


def write_toy_project(root: Path, chunks: int = CHUNKS) -> Path:
    """A dataset spec + dag.yaml of 10 stages: generate -> fan (chunks) -> 8 passthroughs."""
    numbers = root / "numbers"
    numbers.mkdir(parents=True)
    for i in range(chunks):
        (numbers / f"{i:05d}.txt").write_text(f"{i}\n")
    stages: dict = {
        "generate": {"run": "pipeline.bench_toy:generate", "sources": ["numbers"]},
        "fan": {"run": "pipeline.bench_toy:merge", "inputs": ["generate"], "fan_out": {"item": "number", "chunk_size": 1}},
    }
    previous = "fan"
    for i in range(CHAIN):
        stages[f"step{i}"] = {"run": "pipeline.bench_toy:passthrough", "inputs": [previous]}
        previous = f"step{i}"
    (root / "dag.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False))
    spec = root / "toy.yaml"
    spec.write_text(yaml.safe_dump({"name": "bench-toy", "dag": "dag.yaml", "sources": {"numbers": "numbers"}}))
    return spec


def _run(spec: Path, store: Path, workers: int) -> dict:
    executor = make_executor("local", workers, None)
    with Engine(load_dataset(spec), ArtifactStore(store)) as engine:
        try:
            t0 = time.perf_counter()
            _, states = engine.run(executor=executor)
            wall = time.perf_counter() - t0
        finally:
            executor.close()
    return {"wall": wall, "states": {s.stage: s for s in states}}


def _chunk_seconds(store: Path) -> float:
    import json

    return sum(json.loads(p.read_text())["seconds"] for p in store.glob("fan/.chunks/*/chunk.json"))


@benchmark("engine")
def engine_benchmarks() -> list[Result]:
    results: list[Result] = []
    chunks = bench_chunks()
    with tempfile.TemporaryDirectory(prefix="fs-bench-") as tmp:
        root = Path(tmp)
        spec = write_toy_project(root / "project", chunks)
        for workers in (1, 2):
            store = root / f"store-{workers}"
            first = _run(spec, store, workers)
            fan = first["states"]["fan"]
            assert fan.chunks_computed == chunks
            compute = _chunk_seconds(store)
            overhead = (fan.seconds - compute / workers) / chunks * 1000
            results.append({"name": f"engine.chunk_overhead_ms.workers{workers}", "value": overhead, "unit": "ms/chunk",
                            "target": "< 5", "details": {"stage_seconds": fan.seconds, "chunk_compute_seconds": compute,
                                                         "chunks": chunks}})
        store = root / "store-2"
        noops = [_run(spec, store, 2)["wall"] for _ in range(5)]
        results.append({"name": "engine.noop_rerun_s", "value": statistics.median(noops), "unit": "s", "target": "< 1",
                        "details": {"stages": 2 + CHAIN, "chunks": chunks, "runs": noops, "in_process": True}})
        cli = []
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "--dataset", str(spec), "--store", str(store),
                            "--json"], check=True, capture_output=True)
            cli.append(time.perf_counter() - t0)
        results.append({"name": "engine.noop_rerun_cli_s", "value": statistics.median(cli), "unit": "s",
                        "details": {"runs": cli, "note": "whole `facestudio run` process, interpreter start included"}})
        (root / "project" / "numbers" / "00007.txt").write_text("7000\n")
        touched = _run(spec, store, 2)
        fan = touched["states"]["fan"]
        reran = sorted(s for s, st in touched["states"].items() if st.state == RunState.RAN)
        results.append({"name": "engine.touch_one_source_rerun_s", "value": touched["wall"], "unit": "s",
                        "details": {"chunks_computed": fan.chunks_computed, "chunks_reused": fan.chunks_reused,
                                    "reran": reran}})
    return results
