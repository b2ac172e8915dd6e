"""`facestudio bench` on the tiny preset (issue 19): a smoke run of every registered benchmark, shrunk by each
bench module's knobs (some 60 s on 2 cores), on a copy of the session's tiny store, where every stage a bench needs
is cached (the landmarks bench times one forced run of its stage there)."""

from __future__ import annotations

import importlib
import json
import math
import os
import platform
import subprocess
import sys
from collections import defaultdict
from numbers import Real
from pathlib import Path

import pytest
from conftest import REPO, TinyRun

# The smallest sizes that still run every part of every bench: see each bench module's docstring.
SMOKE_ENV = {
    "FACESTUDIO_BENCH_PRESET": "tiny",
    "FACESTUDIO_BENCH_CHUNKS": "100",                      # engine: a 100-chunk fan-out stage (default 1000)
    "FACESTUDIO_BENCH_SCALE": "64,1024",                   # engine.scale: 2 and 32 frames of 32 cameras (to 307,200),
    "FACESTUDIO_BENCH_REPEATS": "1",                       # each timed once (default: the median of 3)
    "FACESTUDIO_BENCH_CAPTURE_WORDS": "1",                 # capture: one word, no expression take, 4 board captures
    "FACESTUDIO_BENCH_CAPTURE_EXPRESSIONS": "",
    "FACESTUDIO_BENCH_CAPTURE_BOARDS": "4",
    "FACESTUDIO_BENCH_ANNOTATIONS_UNTIL": "annotations",   # annotations: ingest + annotations, not every stage
    "FACESTUDIO_BENCH_LANDMARKS_WORKERS": "2",             # landmarks: one stage run (default 1 and 2 workers)
    "FACESTUDIO_BENCH_CAMERAS": "6,12",                    # track: tiny's 6 cameras and 12 (cycled), 4 frames
    "FACESTUDIO_BENCH_TRACK_FRAMES": "4",
    "FACESTUDIO_BENCH_FRAMES": "1,10",                     # texture_expansion: 1 and 10 frames (default 1,10,100)
    "FACESTUDIO_BENCH_VAE_EPOCHS": "2",                    # vae: 2 epochs per sharpness run, 1 timed step per size
    "FACESTUDIO_BENCH_VAE_STEPS": "1",
    "FACESTUDIO_BENCH_VAE_PAPER_BATCH": "1",
    "FACESTUDIO_BENCH_SCRIPT_SCALES": "1,2",               # animation.script_size: tiny's script once and twice, one
    "FACESTUDIO_BENCH_SPLITS": "1",                        # split each (default 1,2,4 with 3 splits)
}
# The benchmarks whose result names end in (or carry) the preset.
PRESET_NAMED = {"capture", "capture.storage", "annotations", "calibrate", "landmarks", "track", "animation",
                "animation.script_size"}


def registered_benchmarks() -> list[str]:
    """What `facestudio bench` runs: the engine's benchmarks and those of dag.yaml's `benchmarks:` modules."""
    from pipeline.dag import load_dag
    from pipeline.spec import DEFAULT_DAG

    before = dict(os.environ)  # a bench module may set a default at import (stages.vae.bench: OMP_WAIT_POLICY)
    try:
        importlib.import_module("pipeline.bench")
        for module in load_dag(DEFAULT_DAG).file.benchmarks:
            importlib.import_module(module)
    finally:
        for name in set(os.environ) - set(before):
            del os.environ[name]
        os.environ.update(before)
    from pipeline.benchmarks import BENCHMARKS

    return list(BENCHMARKS)


def run_bench(store: Path, out: Path) -> tuple[dict, subprocess.CompletedProcess]:
    env = {**os.environ, **SMOKE_ENV, "FACESTUDIO_BENCH_STORE": str(store), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "bench", "--json", str(out)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, f"facestudio bench exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return json.loads(out.read_text()), proc


def manifest(run: TinyRun, stage: str) -> dict:
    return json.loads((run.artifact(stage) / "manifest.json").read_text())


@pytest.mark.slow
def test_bench_smoke_on_tiny(tiny_copy: TinyRun, tmp_path: Path):
    expected = registered_benchmarks()
    assert {"engine", "engine.scale", "capture", "capture.storage", "annotations", "calibrate", "landmarks", "track",
            "texture_expansion", "animation"} <= set(expected), expected
    landmarks_metrics = manifest(tiny_copy, "landmarks")["metrics"]
    report, proc = run_bench(tiny_copy.store, tmp_path / "bench.json")
    assert "facestudio bench" in proc.stdout  # the table, after the JSON was written

    # The reused store is as the session's run left it: every bench found its stages cached, and landmarks' forced
    # runs remade the same files under the same key.
    changed = {stage: s["digest"] for stage, s in tiny_copy.summary["stages"].items()
               if manifest(tiny_copy, stage)["digest"] != s["digest"]}
    assert not changed, f"the bench changed these artifacts of the store it reused: {changed}"

    # The machine the figures were measured on.
    machine = report["machine"]
    assert {"platform", "cpu", "cores", "memory_gib", "python"} <= set(machine), machine
    assert machine["cores"] == os.cpu_count() and machine["python"] == platform.python_version(), machine
    assert machine["memory_gib"] > 0 and machine["cpu"] and machine["platform"], machine
    assert isinstance(report["started"], Real)

    # Every registered benchmark reported, and every result is a named, finite number with a unit.
    results = report["results"]
    by_bench: dict[str, list[dict]] = defaultdict(list)
    for r in results:
        by_bench[r.get("benchmark")].append(r)
    assert set(by_bench) == set(expected), f"no results from {sorted(set(expected) - set(by_bench))}; " \
                                           f"unknown: {sorted(set(by_bench) - set(expected), key=str)}"
    bad = [r for r in results if not (isinstance(r.get("name"), str) and r["name"]
                                      and isinstance(r.get("value"), Real) and not isinstance(r["value"], bool)
                                      and math.isfinite(r["value"]) and isinstance(r.get("unit"), str) and r["unit"])]
    assert not bad, f"results without a name, a finite number or a unit: {bad}"
    names = [r["name"] for r in results]
    assert len(names) == len(set(names)), f"duplicate names: {sorted(n for n in names if names.count(n) > 1)}"

    # The tiny preset, named where the benches name it; never the demo.
    assert not [n for n in names if "demo" in n.split(".")], names
    unnamed = [r["name"] for b in PRESET_NAMED for r in by_bench[b] if "tiny" not in r["name"].split(".")]
    assert not unnamed, f"results without the preset in their name: {unnamed}"

    value = {r["name"]: r["value"] for r in results}
    details = {r["name"]: r.get("details") or {} for r in results}

    # Sanity relations (none on wall-clock time).
    for r in results:
        if r["unit"] in ("fps", "steps/s", "frames/s", "camera-frames/s", "s", "ms", "MiB", "B/camera-frame"):
            assert r["value"] > 0, r  # a rate, a time or a size
    # engine: the knob's 100 chunks; touching one source file reruns exactly one chunk of them.
    assert details["engine.chunk_overhead_ms.workers1"]["chunks"] == 100
    touched = details["engine.touch_one_source_rerun_s"]
    assert (touched["chunks_computed"], touched["chunks_reused"]) == (1, 99), touched
    # engine.scale: the knob's two sizes, each a no-op; chunks of 16 frames, the slope taken between the two.
    for items in (64, 1024):
        scale = details[f"engine.scale.noop_rerun_s.items{items}"]
        assert (scale["items"], scale["chunks"], scale["runs"]) == (items, -(-items // 512), 1), scale
    assert details["engine.scale.noop_rerun_s_per_item_us"]["between"] == [64, 1024]
    # capture.storage: the tiny store's capture artifact, by folder, each of the recording's files kept once.
    storage = details["capture.bytes_per_camera_frame.tiny"]
    assert storage["camera_frames"] == manifest(tiny_copy, "capture")["metrics"]["camera_frames"] == 570, storage
    assert sum(storage["bytes_by_folder"].values()) == storage["bytes"], storage
    assert value["capture.bytes_per_camera_frame.tiny"] == storage["bytes"] / 570
    assert {"frames", "calib", "recording/takes"} <= set(storage["bytes_by_folder"]), storage
    assert not {"recording/calib", "recording/rig", "recording/ground_truth"} & set(storage["bytes_by_folder"]), storage
    # capture: 6 cameras, one take, 4 board captures; every rendered frame decoded.
    render = details["capture.render_camera_frames_per_s.tiny"]
    assert (render["cameras"], render["takes"], render["board_captures"]) == (6, 1, 4), render
    assert render["camera_frames"] == render["frames"] * render["cameras"], render
    # annotations: the fix reruns annotations alone, not the ingest, so it is a fraction of the run that ingested.
    fix = details["annotations.fix_rerun_fraction.tiny"]
    assert fix["reran"] == ["annotations"], fix
    assert 0 < value["annotations.fix_rerun_fraction.tiny"] < 1, fix
    # calibrate: tiny's 6 cameras, sub-pixel on its synthetic boards.
    opencv = details["calibrate.opencv_seconds.tiny"]
    assert opencv["cameras"] == 6 and opencv["rms_px"] < 1, opencv
    # landmarks: the one stage run (2 workers) over every camera-frame of tiny.
    stage = details["landmarks.stage_ms_per_camera_frame.tiny.workers2"]
    assert stage["camera_frames"] == landmarks_metrics["camera_frames"], (stage, landmarks_metrics)
    # track: every objective tracked the bench's frames at each camera count, and E_img (each image reference) moved
    # the weights off landmarks alone's. How fast each runs is the bench's figure: on 4 tiny frames beside the other
    # tests' work even landmarks alone came out slower than E_img in CI.
    # full: the defaults' image_reference, both; full-unrefined: the same without b_refine_weight's last solve of b
    objectives = ("landmarks", "full", "full-views", "full-neutral", "full-unrefined")
    print("track weight change against landmarks alone, spreads:", {n: round(d["b_change_spreads"], 4)
                                                                    for n, d in details.items() if "b_change_spreads" in d})
    for cameras in (6, 12):
        for objective in objectives:
            result = details[f"track.fps.tiny.{objective}.cameras{cameras}"]
            assert result["frames"] == result["tracked"] == 4, result
            if objective != "landmarks":
                change = result["b_change_spreads"]
                # measured 0.27 to 0.48 spreads on tiny, whose landmarks are coarse (1.7 px): E_img has much to say
                assert math.isfinite(change) and change > 0.05, (cameras, objective, result)
        # the last solve of b alone, at E_img's weight 9, moves them further: measured 0.51 and 0.54 spreads against
        # 0.31 and 0.32 without it
        full, unrefined = (details[f"track.fps.tiny.{o}.cameras{cameras}"]["b_change_spreads"]
                           for o in ("full", "full-unrefined"))
        assert full > unrefined + 0.05, (cameras, full, unrefined)
    assert {n for n in names if n.startswith("track.")} == {f"track.fps.tiny.{o}.cameras{c}" for o in objectives
                                                            for c in (6, 12)}
    # texture_expansion: the knob's sizes; ten frames need more memory than one; ours no worse than GCO's.
    assert {n.rsplit(".", 1)[1] for n in names if n.startswith("texture_expansion.")} == {"frames1", "frames10"}
    assert value["texture_expansion.peak_mb.frames10"] > value["texture_expansion.peak_mb.frames1"]
    for frames in (1, 10):
        if f"texture_expansion.energy_ratio.frames{frames}" in value:
            assert value[f"texture_expansion.energy_ratio.frames{frames}"] <= 1.01
    # animation: both networks trained, decoding at batch 1.
    assert {"animation.train_seconds.tiny", "animation.train_seconds_current_only.tiny",
            "animation.decode_steps_per_s.tiny"} <= set(value)
    # animation.script_size: tiny's script (3 words, one expression) once and twice over, one split each.
    assert {n for n in names if n.startswith("animation.script_size.")} == {
        f"animation.script_size.tiny.x{k}.rmse_test" for k in (1, 2)}
    for k in (1, 2):
        size = details[f"animation.script_size.tiny.x{k}.rmse_test"]
        assert size["sequences"] == 4 * k and len(size["splits"]) == 1, size
        assert value[f"animation.script_size.tiny.x{k}.rmse_test"] == pytest.approx(size["splits"][0], abs=1e-4), size
    assert (details["animation.script_size.tiny.x2.rmse_test"]["sequence_frames"]
            > 1.5 * details["animation.script_size.tiny.x1.rmse_test"]["sequence_frames"])
