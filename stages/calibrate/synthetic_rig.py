"""A synthetic preset's rig and its board captures alone, rendered and detected without the performance:
what the calibrate bench and the ground-truth test calibrate (the demo's 2,400 board images take about 40 s
in two processes; its performance six minutes)."""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import yaml

from calibration.boards import BoardSpec, Detection, detect, parse_board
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


def rig_captures(preset: Path, workers: int | None = None) -> RigCaptures:
    """The preset's rig and its board captures, rendered and detected in `workers` processes (default: one per
    core, each with its own GL context); the same views in any number of them."""
    from stages.capture.studio import make_camera_rig
    from stages.capture.synthetic import SyntheticSpec, board_poses

    params = yaml.safe_load(preset.read_text())["params"]
    spec = SyntheticSpec.model_validate(params["capture"]["synthetic"])
    seed = params["capture"].get("seed", 0)
    rng = np.random.default_rng(seed)
    cameras = make_camera_rig(spec.studio, rng)
    board = parse_board(spec.board)
    T_world_board = board_poses(spec.board_captures, spec.board_tilt_deg, rng, board)
    workers = max(1, min(workers or len(os.sched_getaffinity(0)), len(T_world_board)))
    shares = [list(range(k, len(T_world_board), workers)) for k in range(workers)]
    job = partial(_detect_captures, spec, cameras, T_world_board, seed)
    if workers == 1:
        found = [job(shares[0])]
    else:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            found = list(pool.map(job, shares))
    order = {c.id: k for k, c in enumerate(cameras)}
    detections = sorted((d for share in found for d in share[0]), key=lambda d: (d[0], order[d[1]]))
    views: dict[str, list[View]] = {c.id: [] for c in cameras}
    for n, cam_id, detection in detections:
        views[cam_id].append(View(f"{n:03d}", detection))
    coefficients = params.get("calibrate", {}).get("coefficients", 8)
    return RigCaptures(cameras, board, views, {c.id: (c.width, c.height) for c in cameras}, coefficients,
                       sum(share[1] for share in found) / (len(T_world_board) * len(cameras)))


def _detect_captures(spec, cameras: list[Camera], T_world_board: list[np.ndarray], seed: int,
                     captures: list[int]) -> tuple[list[tuple[int, str, Detection]], float]:
    """One worker's share: (capture, camera id, detection) of every board it finds, and the seconds spent
    detecting."""
    from stages.capture.render import Renderer
    from stages.capture.synthetic import board_captures

    board = parse_board(spec.board)
    found, detect_s = [], 0.0
    for n, cam, rgb in board_captures(spec, cameras, Renderer(supersample=spec.supersample), T_world_board, seed,
                                      captures):
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        t0 = time.perf_counter()
        detection = detect(board, gray)
        detect_s += time.perf_counter() - t0
        if len(detection):
            found.append((n, cam.id, detection))
    return found, detect_s
