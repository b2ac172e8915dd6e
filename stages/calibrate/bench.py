"""Calibration benchmarks on the demo rig's board captures: detection time per image, calibration time,
and OpenCV's and mrcal's errors against the ground truth side by side.

Knob (environment): FACESTUDIO_BENCH_PRESET, the synthetic preset whose rig and board captures are used (default
demo: 200 captures x 12 cameras, some 140 s on 2 cores; tiny, 24 x 6, for a smoke test). Names end in the preset.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from pipeline.benchmarks import Result, benchmark

REPO = Path(__file__).resolve().parents[2]


@benchmark("calibrate")
def calibrate_benchmarks() -> list[Result]:
    from calibration.errors import CalibrationError
    from calibration.exports import mrcal_lensmodel
    from calibration.mrcal_backend import calibrate_mrcal, seed_from
    from calibration.rig import ground_truth_errors
    from calibration.solve import calibrate

    from .synthetic_rig import rig_captures

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    rig = rig_captures(REPO / "datasets" / f"{preset}.yaml")
    truth = {c.id: c for c in rig.cameras}
    images = sum(len(v) for v in rig.views.values())
    t0 = time.perf_counter()
    cal = calibrate(rig.views, rig.sizes, rig.board, rig.coefficients)
    opencv_s = time.perf_counter() - t0
    results = [
        {"name": f"calibrate.detect_ms_per_image.{preset}", "value": rig.detect_seconds_per_image * 1000, "unit": "ms",
         "details": {"images": images, "board": rig.board.text}},
        {"name": f"calibrate.opencv_seconds.{preset}", "value": opencv_s, "unit": "s",
         "details": {"cameras": len(rig.cameras), "rms_px": cal.rig.rms, **ground_truth_errors(cal.cameras, truth)}},
    ]
    t0 = time.perf_counter()
    size = next(iter(rig.sizes.values()))
    try:
        m = calibrate_mrcal(rig.views, rig.board, size, float(cal.cameras[0].K[0, 0]), mrcal_lensmodel(rig.coefficients),
                            seed_from(cal))
        errors = ground_truth_errors(m.cameras, truth)
        details = {"method": m.method, "rms_px": m.rms, "converged": m.rms < 10 * cal.rig.rms, "outliers": m.outliers,
                   "joint": m.joint, "focal_err_pct": errors["focal_err_pct"]}
        if m.joint:
            details.update(errors)
    except CalibrationError as exc:
        details = {"failed": str(exc)}
    results.append({"name": f"calibrate.mrcal_seconds.{preset}", "value": time.perf_counter() - t0, "unit": "s",
                    "details": details})
    return results
