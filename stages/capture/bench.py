"""Capture benchmarks: synthetic render throughput on the demo studio, and ingest decode throughput."""

from __future__ import annotations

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

    demo = yaml.safe_load((REPO / "datasets" / "demo.yaml").read_text())["params"]["capture"]["synthetic"]
    demo["script"].update(speech_takes=1, words_per_take=3, expression_takes=[["smile"]])
    spec = SyntheticSpec.model_validate(demo)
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
        {"name": "capture.render_camera_frames_per_s.demo", "value": n / render_s, "unit": "camera-frames/s",
         "details": {**summary, "seconds": render_s, "resolution": [spec.studio.width, spec.studio.height],
                     "supersample": spec.supersample, "note": "render + sensor model + H.264 encode, demo studio, short script"}},
        {"name": "capture.decode_camera_frames_per_s.demo", "value": summary["camera_frames"] / decode_s,
         "unit": "camera-frames/s", "details": {"seconds": decode_s, "workers": 2, "store": "PNG per frame, level 1"}},
    ]
