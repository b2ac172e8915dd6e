"""Annotations benchmark: the rerun after a one-take annotation fix, as a fraction of the full run.

The preset's synthetic capture is exported as a recording, which is run (ingest and every stage), then one label of
one take's ELAN file is changed and the recording run again.

Knobs (environment):
    FACESTUDIO_BENCH_PRESET             the synthetic preset (default demo)
    FACESTUDIO_BENCH_STORE              a store that has the preset's capture, exported from there (default: a fresh
                                        temporary one, where the capture is rendered first)
    FACESTUDIO_BENCH_ANNOTATIONS_UNTIL  the last stage of both runs of the recording (default: every stage; the
                                        smoke test in tests/test_bench.py stops at annotations: ingest + annotations)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline.benchmarks import Result, benchmark

REPO = Path(__file__).resolve().parents[2]


def _facestudio(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", *args, "--json"], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


@benchmark("annotations")
def fix_rerun() -> list[Result]:
    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    until = os.environ.get("FACESTUDIO_BENCH_ANNOTATIONS_UNTIL")
    extra = ("--until", until) if until else ()
    with tempfile.TemporaryDirectory(prefix="fs-bench-ann-") as tmp:
        synthetic_store = Path(os.environ.get("FACESTUDIO_BENCH_STORE", Path(tmp) / "synthetic"))
        store, rec = Path(tmp) / "store", Path(tmp) / "recording"
        _facestudio("run", "--dataset", f"datasets/{preset}.yaml", "--store", str(synthetic_store), "--until", "capture")
        subprocess.run([sys.executable, "-m", "pipeline.cli", "export-recording", "--dataset", f"datasets/{preset}.yaml",
                        "--store", str(synthetic_store), "--out", str(rec)], cwd=REPO, check=True, capture_output=True)
        t0 = time.perf_counter()
        full = _facestudio("run", "--dataset", str(rec / "dataset.yaml"), "--store", str(store), *extra)
        full_s = time.perf_counter() - t0
        eaf = sorted((rec / "annotations").glob("*.eaf"))[0]
        text = eaf.read_text()
        label = text.split("<ANNOTATION_VALUE>")[1].split("<")[0]
        eaf.write_text(text.replace(f"<ANNOTATION_VALUE>{label}<", f"<ANNOTATION_VALUE>{'a' if label != 'a' else 'E'}<", 1))
        t0 = time.perf_counter()
        fixed = _facestudio("run", "--dataset", str(rec / "dataset.yaml"), "--store", str(store), *extra)
        fix_s = time.perf_counter() - t0
    reran = sorted(k for k, v in fixed["stages"].items() if v["state"] == "ran")
    return [{"name": f"annotations.fix_rerun_fraction.{preset}", "value": fix_s / full_s, "unit": "fraction",
             "details": {"full_run_s": full_s, "fix_rerun_s": fix_s, "reran": reran, "file": eaf.name,
                         "stages": sorted(full["stages"]),
                         "note": "full run = ingest of the exported recording + every stage"
                                 + (f" up to {until}" if until else "")}}]
