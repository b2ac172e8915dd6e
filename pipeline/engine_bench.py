"""The engine's benchmarks on a 10-stage toy DAG: one with a 1,000-chunk fan-out stage, and the paper's scale.

`engine` measures the overhead per chunk, a no-op rerun and the rerun after one touched source. `engine.scale`
measures status and a no-op rerun on a store whose source artifact holds N camera-frames (32 cameras, like the
paper's studio) and whose fan-out stage takes them as N items in chunks of 16 frames x 32 cameras: the paper's
recording is 32 x 9,200 = 294,400 camera-frames.

Knobs (environment): FACESTUDIO_BENCH_CHUNKS, the fan-out stage's chunk count (default 1000, at least 8: the
touched source is number 7; the smoke test in tests/test_bench.py runs 100); FACESTUDIO_BENCH_SCALE, the item
counts of `engine.scale`, multiples of 32 (default 1024,10240,102400,307200); FACESTUDIO_BENCH_REPEATS, the
runs whose median `engine.scale` reports (default 3).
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
SCALE_ITEMS = (1024, 10_240, 102_400, 307_200)  # 1k to 300k in whole frames of 32 cameras
SCALE_CAMERAS = 32
SCALE_CHUNK = 16 * SCALE_CAMERAS


def bench_chunks() -> int:
    """The fan-out stage's chunk count: FACESTUDIO_BENCH_CHUNKS, default CHUNKS."""
    chunks = int(os.environ.get("FACESTUDIO_BENCH_CHUNKS", CHUNKS))
    if chunks < 8:
        raise ValueError(f"FACESTUDIO_BENCH_CHUNKS={chunks}: at least 8 (the touched source is number 7)")
    return chunks


def scale_items() -> list[int]:
    """The item counts of `engine.scale`: FACESTUDIO_BENCH_SCALE (comma-separated), default SCALE_ITEMS."""
    raw = os.environ.get("FACESTUDIO_BENCH_SCALE")
    counts = [int(v) for v in raw.split(",")] if raw else list(SCALE_ITEMS)
    if any(c < SCALE_CAMERAS or c % SCALE_CAMERAS for c in counts):
        raise ValueError(f"FACESTUDIO_BENCH_SCALE={raw}: whole frames of {SCALE_CAMERAS} cameras (multiples of it)")
    return counts


def _chain(stages: dict, previous: str) -> dict:
    for i in range(CHAIN):
        stages[f"step{i}"] = {"run": "pipeline.bench_toy:passthrough", "inputs": [previous]}
        previous = f"step{i}"
    return stages


def write_scale_project(root: Path, items: int) -> Path:
    """A dataset spec + dag.yaml of 10 stages: generate_frames (items camera-frames) -> fan -> 8 passthroughs."""
    recording = root / "recording"
    recording.mkdir(parents=True)
    (recording / "session.txt").write_text(f"{items} camera-frames\n")
    stages = {
        "generate": {"run": "pipeline.bench_toy:generate_frames", "sources": ["recording"],
                     "params": {"cameras": SCALE_CAMERAS, "frames": items // SCALE_CAMERAS}},
        "fan": {"run": "pipeline.bench_toy:merge", "inputs": ["generate"],
                "fan_out": {"item": "camera-frame", "chunk_size": SCALE_CHUNK}},
    }
    (root / "dag.yaml").write_text(yaml.safe_dump({"stages": _chain(stages, "fan")}, sort_keys=False))
    spec = root / "scale.yaml"
    spec.write_text(yaml.safe_dump({"name": "bench-scale", "dag": "dag.yaml", "sources": {"recording": "recording"}}))
    return spec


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
    (root / "dag.yaml").write_text(yaml.safe_dump({"stages": _chain(stages, "fan")}, sort_keys=False))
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


def _plan_seconds(spec: Path, store: Path) -> float:
    with Engine(load_dataset(spec), ArtifactStore(store)) as engine:
        t0 = time.perf_counter()
        plan = engine.plan()
        wall = time.perf_counter() - t0
    assert all(s.state == RunState.CACHED for s in plan), [(s.stage, s.state) for s in plan]
    return wall


def _cli_seconds(*argv: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pipeline.cli", *argv], check=True, capture_output=True)
    return time.perf_counter() - t0


@benchmark("engine.scale")
def engine_scale_benchmarks() -> list[Result]:
    """Status and a no-op rerun from 1k to 300k items; the per-item slope between the two largest counts."""
    results: list[Result] = []
    rows = []
    repeats = int(os.environ.get("FACESTUDIO_BENCH_REPEATS", 3))
    for items in scale_items():
        with tempfile.TemporaryDirectory(prefix="fs-bench-scale-") as tmp:
            root = Path(tmp)
            spec, store = write_scale_project(root / "project", items), root / "store"
            first = _run(spec, store, 1)
            assert first["states"]["fan"].chunks_computed == -(-items // SCALE_CHUNK), first["states"]["fan"]
            noop = statistics.median(_run(spec, store, 1)["wall"] for _ in range(repeats))
            status = statistics.median(_plan_seconds(spec, store) for _ in range(repeats))
            args = ("--dataset", str(spec), "--store", str(store), "--json")
            cli_noop = statistics.median(_cli_seconds("run", *args) for _ in range(repeats))
            cli_status = statistics.median(_cli_seconds("status", *args) for _ in range(repeats))
            assert all(s.state == RunState.CACHED for s in _run(spec, store, 1)["states"].values())
        row = {"items": items, "first_run_s": first["wall"], "noop_rerun_s": noop, "status_s": status,
               "noop_rerun_cli_s": cli_noop, "status_cli_s": cli_status}
        rows.append(row)
        for name in ("noop_rerun_s", "status_s", "noop_rerun_cli_s", "status_cli_s"):
            results.append({"name": f"engine.scale.{name}.items{items}", "value": row[name], "unit": "s",
                            **({"target": "< 1"} if name == "noop_rerun_s" and items >= 294_400 else {}),
                            "details": {"items": items, "chunks": -(-items // SCALE_CHUNK),
                                        "first_run_s": first["wall"], "runs": repeats}})
    if len(rows) >= 2:
        a, b = rows[-2], rows[-1]
        for name in ("noop_rerun_s", "status_s"):
            slope = (b[name] - a[name]) / (b["items"] - a["items"]) * 1e6
            results.append({"name": f"engine.scale.{name}_per_item_us", "value": slope, "unit": "us/item",
                            "details": {"between": [a["items"], b["items"]], "rows": rows}})
    return results
