"""Capture benchmarks: synthetic render throughput on a preset's studio (default the demo's), ingest decode throughput,
and the capture artifact's bytes per camera-frame.

The script is cut to one speech take of 3 words and a smile; names end in the preset. The storage figure is the
stage's own artifact for the whole preset, made (or found) in FACESTUDIO_BENCH_STORE (default: a fresh store).

Knobs (environment):
    FACESTUDIO_BENCH_PRESET               the synthetic preset whose studio is rendered (default demo: some 150 s on 2
                                          cores, most of it the 200 x 12 board captures; tiny: 6 cameras, 320 x 240)
    FACESTUDIO_BENCH_CAPTURE_WORDS        the words of the speech take (default 3)
    FACESTUDIO_BENCH_CAPTURE_EXPRESSIONS  the expressions of the expression take, a comma list (default "smile"; empty:
                                          no expression take)
    FACESTUDIO_BENCH_CAPTURE_BOARDS       the board captures (default: the preset's)
    FACESTUDIO_BENCH_STORE                a store to reuse for the storage figure (the preset's capture stage)
The smoke test in tests/test_bench.py renders tiny with 1 word, no expression take and 4 board captures.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from pipeline.benchmarks import Result, benchmark

REPO = Path(__file__).resolve().parents[2]


@benchmark("capture")
def capture_benchmarks() -> list[Result]:
    from stages.labels import load_label_table

    from .recording import ingest, validate_recording
    from .synthetic import SyntheticSpec, render_recording

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    synthetic = yaml.safe_load((REPO / "datasets" / f"{preset}.yaml").read_text())["params"]["capture"]["synthetic"]
    words = int(os.environ.get("FACESTUDIO_BENCH_CAPTURE_WORDS", 3))
    expressions = [e.strip() for e in os.environ.get("FACESTUDIO_BENCH_CAPTURE_EXPRESSIONS", "smile").split(",") if e.strip()]
    synthetic["script"].update(speech_takes=1, words_per_take=words, expression_takes=[expressions] if expressions else [])
    if "FACESTUDIO_BENCH_CAPTURE_BOARDS" in os.environ:
        synthetic["board_captures"] = int(os.environ["FACESTUDIO_BENCH_CAPTURE_BOARDS"])
    spec = SyntheticSpec.model_validate(synthetic)
    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    with tempfile.TemporaryDirectory(prefix="fs-bench-capture-") as tmp:
        root = Path(tmp) / "recording"
        t0 = time.perf_counter()
        summary = render_recording(spec, table, root, seed=2)
        render_s = time.perf_counter() - t0
        recording = validate_recording(root)
        t0 = time.perf_counter()
        ingest(recording, Path(tmp) / "store", workers=2)
        decode_s = time.perf_counter() - t0
    n = summary["camera_frames"] + summary["board_captures"] * summary["cameras"]
    return [
        {"name": f"capture.render_camera_frames_per_s.{preset}", "value": n / render_s, "unit": "camera-frames/s",
         "details": {**summary, "seconds": render_s, "resolution": [spec.studio.width, spec.studio.height],
                     "supersample": spec.supersample,
                     "note": f"render + sensor model + H.264 encode, {preset} studio, short script"}},
        {"name": f"capture.decode_camera_frames_per_s.{preset}", "value": summary["camera_frames"] / decode_s,
         "unit": "camera-frames/s", "details": {"seconds": decode_s, "workers": 2, "store": "PNG per frame, level 1"}},
    ]


def bytes_by_folder(artifact: Path) -> dict[str, int]:
    """The artifact's bytes on disk by what they hold: its top folders, recording/'s by their own, the rest as files."""
    sizes: dict[str, int] = {}
    for path in artifact.rglob("*"):
        if path.is_file() and not path.is_symlink():
            parts = path.relative_to(artifact).parts
            group = "/".join(parts[:2]) if parts[0] == "recording" and len(parts) > 2 else parts[0] if len(parts) > 1 else "files"
            sizes[group] = sizes.get(group, 0) + path.stat().st_size
    return dict(sorted(sizes.items()))


@benchmark("capture.storage")
def capture_storage() -> list[Result]:
    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    with tempfile.TemporaryDirectory(prefix="fs-bench-capture-store-") as tmp:
        store = Path(os.environ.get("FACESTUDIO_BENCH_STORE", Path(tmp) / "store"))
        out = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "--dataset", f"datasets/{preset}.yaml",
                              "--store", str(store), "--until", "capture", "--json"], cwd=REPO, check=True,
                             capture_output=True, text=True).stdout
        key = json.loads(out)["stages"]["capture"]["key"]
        artifact = store / "capture" / key
        metrics = json.loads((artifact / "manifest.json").read_text())["metrics"]
        sizes = bytes_by_folder(artifact)
    camera_frames = metrics["camera_frames"]
    total = sum(sizes.values())
    return [{"name": f"capture.bytes_per_camera_frame.{preset}", "value": total / camera_frames, "unit": "B/camera-frame",
             "details": {"bytes": total, "camera_frames": camera_frames, "board_captures": metrics["board_captures"],
                         "cameras": metrics["cameras"], "bytes_by_folder": sizes,
                         "per_camera_frame_by_folder": {k: v / camera_frames for k, v in sizes.items()}}}]
