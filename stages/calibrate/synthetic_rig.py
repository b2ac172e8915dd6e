"""A synthetic preset's rig and its board captures alone, rendered and detected without the performance:
what the calibrate bench and the ground-truth test calibrate (the demo's 2,400 board images take about a
minute; its performance six)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from calibration.boards import BoardSpec, detect, parse_board
from calibration.camera import Camera
from calibration.intrinsics import View


@dataclass
class RigCaptures:
    cameras: list[Camera]  # the ground truth
    board: BoardSpec
    views: dict[str, list[View]]
    sizes: dict[str, tuple[int, int]]
    coefficients: int  # the preset's calibrate param
    detect_seconds_per_image: float


def rig_captures(preset: Path) -> RigCaptures:
    from stages.capture.render import Renderer
    from stages.capture.studio import make_camera_rig
    from stages.capture.synthetic import SyntheticSpec, board_captures, board_poses

    params = yaml.safe_load(preset.read_text())["params"]
    spec = SyntheticSpec.model_validate(params["capture"]["synthetic"])
    seed = params["capture"].get("seed", 0)
    rng = np.random.default_rng(seed)
    cameras = make_camera_rig(spec.studio, rng)
    board = parse_board(spec.board)
    T_world_board = board_poses(spec.board_captures, spec.board_tilt_deg, rng, board)
    views: dict[str, list[View]] = {c.id: [] for c in cameras}
    detect_s = 0.0
    for n, cam, rgb in board_captures(spec, cameras, Renderer(supersample=spec.supersample), T_world_board, seed):
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        t0 = time.perf_counter()
        detection = detect(board, gray)
        detect_s += time.perf_counter() - t0
        if len(detection):
            views[cam.id].append(View(f"{n:03d}", detection))
    coefficients = params.get("calibrate", {}).get("coefficients", 8)
    return RigCaptures(cameras, board, views, {c.id: (c.width, c.height) for c in cameras}, coefficients,
                       detect_s / (len(T_world_board) * len(cameras)))
