"""Calibration benchmarks on the demo rig's board captures: detection time per image, calibration time,
and OpenCV's and mrcal's errors against the ground truth side by side."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from pipeline.bench import Result, benchmark

REPO = Path(__file__).resolve().parents[2]


def _demo_board_views():
    from calibration.boards import detect, parse_board
    from calibration.intrinsics import View
    from stages.capture.render import Renderer, sensor
    from stages.capture.studio import make_rig
    from stages.capture.synthetic import BACKGROUND, SyntheticSpec, board_mesh, board_poses, place_board

    demo = yaml.safe_load((REPO / "datasets" / "demo.yaml").read_text())["params"]
    spec = SyntheticSpec.model_validate(demo["capture"]["synthetic"])
    rng = np.random.default_rng(demo["capture"]["seed"])
    cameras = make_rig(spec.studio, rng)
    board = parse_board(spec.board)
    renderer = Renderer(supersample=spec.supersample)
    mesh, outline = board_mesh(renderer, board)
    images = {c.id: [] for c in cameras}
    for k, T in enumerate(board_poses(spec.board_captures, spec.board_tilt_deg, rng, board)):
        place_board(mesh, outline, T)
        for ci, cam in enumerate(cameras):
            rgb = sensor(renderer.render(cam, [mesh], BACKGROUND), cam, np.random.default_rng([ci, k]),
                         spec.noise_sigma, spec.blur_sigma)
            images[cam.id].append((f"{k:03d}", cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)))
    t0 = time.perf_counter()
    views = {c: [View(name, detect(board, gray)) for name, gray in imgs] for c, imgs in images.items()}
    detect_s = (time.perf_counter() - t0) / sum(len(v) for v in images.values())
    return cameras, board, views, detect_s, demo["calibrate"]["coefficients"], (spec.studio.width, spec.studio.height)


@benchmark("calibrate")
def calibrate_benchmarks() -> list[Result]:
    from calibration.mrcal_backend import calibrate_mrcal
    from calibration.pipeline import calibrate
    from calibration.rig import pose_errors
    from pipeline.errors import UserError

    cameras, board, views, detect_s, coefficients, size = _demo_board_views()
    truth = {c.id: c for c in cameras}
    t0 = time.perf_counter()
    cal = calibrate(views, {c: size for c in views}, board, coefficients)
    opencv_s = time.perf_counter() - t0
    rot, trans = pose_errors(cal.cameras, truth)
    focal = max(abs(c.K[0, 0] / truth[c.id].K[0, 0] - 1) * 100 for c in cal.cameras)
    results = [
        {"name": "calibrate.detect_ms_per_image.demo", "value": detect_s * 1000, "unit": "ms",
         "details": {"images": sum(len(v) for v in views.values()), "board": board.text}},
        {"name": "calibrate.opencv_seconds.demo", "value": opencv_s, "unit": "s",
         "details": {"cameras": len(cameras), "rms_px": cal.rig.rms, "focal_err_pct": focal, "rot_err_deg": rot,
                     "trans_err_mm": trans}},
    ]
    t0 = time.perf_counter()
    try:
        m = calibrate_mrcal(views, board, size, float(cal.cameras[0].K[0, 0]), "LENSMODEL_OPENCV5")
        details = {"rms_px": m.rms, "outliers": m.outliers, "joint": m.joint,
                   "focal_err_pct": max(abs(c.K[0, 0] / truth[c.id].K[0, 0] - 1) * 100 for c in m.cameras)}
        if m.joint:
            details["rot_err_deg"], details["trans_err_mm"] = pose_errors(m.cameras, truth)
    except UserError as exc:
        details = {"failed": str(exc)}
    results.append({"name": "calibrate.mrcal_seconds.demo", "value": time.perf_counter() - t0, "unit": "s", "details": details})
    return results
