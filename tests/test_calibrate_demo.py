"""The demo's rig against its ground truth: its 12 cameras and 200 board captures rendered and detected here, without
the performance (a minute of the suite, so a file of its own that make test's workers start early)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.mark.slow
def test_demo_rig_meets_the_ground_truth_targets():
    from calibration.rig import ground_truth_errors
    from calibration.solve import calibrate
    from stages.calibrate.synthetic_rig import rig_captures

    rig = rig_captures(Path(__file__).resolve().parents[1] / "datasets" / "demo.yaml")
    cal = calibrate(rig.views, rig.sizes, rig.board, rig.coefficients)
    errors = ground_truth_errors(cal.cameras, {c.id: c for c in rig.cameras})
    print("demo rig:", {k: round(v, 4) for k, v in errors.items()}, "rms", round(cal.rig.rms, 4))
    assert cal.rig.rms < 0.1
    assert errors["focal_err_pct"] < 0.2 and errors["rot_err_deg"] < 0.05 and errors["trans_err_mm"] < 0.5
    assert errors["ray_err_deg"] < 0.02
