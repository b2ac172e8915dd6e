"""Capture benchmarks: synthetic render throughput on a preset's studio (default the demo's), and ingest decode throughput.

The script is cut to one speech take of 3 words and a smile; names end in the preset.

Knobs (environment):
    FACESTUDIO_BENCH_PRESET               the synthetic preset whose studio is rendered (default demo: some 150 s on 2
                                          cores, most of it the 200 x 12 board captures; tiny: 6 cameras, 320 x 240)
    FACESTUDIO_BENCH_CAPTURE_WORDS        the words of the speech take (default 3)
    FACESTUDIO_BENCH_CAPTURE_EXPRESSIONS  the expressions of the expression take, a comma list (default "smile"; empty:
                                          no expression take)
    FACESTUDIO_BENCH_CAPTURE_BOARDS       the board captures (default: the preset's)
The smoke test in tests/test_bench.py renders tiny with 1 word, no expression take and 4 board captures.
"""

from __future__ import annotations

import os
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
