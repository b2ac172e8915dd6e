"""Solve a calibration from images to cameras: detect, intrinsics per camera, joint rig, cross-validation.

Used by the calibrate stage and by `facestudio calibrate-images`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .boards import BoardSpec, detect
from .camera import Camera
from .errors import CalibrationError
from .intrinsics import IntrinsicResult, View, calibrate_intrinsics
from .rig import RigResult, calibrate_rig


@dataclass
class CameraImages:
    id: str
    images: dict[str, Path]  # capture name -> image


@dataclass
class Calibration:
    board: BoardSpec
    size: dict[str, tuple[int, int]]
    views: dict[str, list[View]]
    intrinsics: dict[str, IntrinsicResult]
    rig: RigResult | None
    failed: dict[str, list[str]] = field(default_factory=dict)  # camera -> captures without corners

    @property
    def cameras(self) -> list[Camera]:
        return self.rig.cameras if self.rig is not None else [r.camera for r in self.intrinsics.values()]


def detect_all(cameras: list[CameraImages], board: BoardSpec,
               progress: Callable[[], None] | None = None
               ) -> tuple[dict[str, list[View]], dict[str, tuple[int, int]], dict[str, list[str]]]:
    views, sizes, failed = {}, {}, {}
    for cam in cameras:
        views[cam.id], failed[cam.id] = [], []
        for name, path in sorted(cam.images.items()):
            gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise CalibrationError(f"{path}: unreadable image")
            size = (gray.shape[1], gray.shape[0])
            if cam.id in sizes and sizes[cam.id] != size:
                raise CalibrationError(f"{path}: {size[0]}x{size[1]}, but the other images of camera {cam.id} are "
                                       f"{sizes[cam.id][0]}x{sizes[cam.id][1]}: one camera, one image size")
            sizes[cam.id] = size
            det = detect(board, gray)
            views[cam.id].append(View(name, det))
            if len(det) == 0:
                failed[cam.id].append(name)
            if progress:
                progress()
    return views, sizes, failed


def calibrate(views: dict[str, list[View]], sizes: dict[str, tuple[int, int]], board: BoardSpec, coefficients: int = 8,
              outlier_sigma: float = 4.0, joint: bool = True, refine_intrinsics: bool = True, min_views: int = 4) -> Calibration:
    intrinsics = {c: calibrate_intrinsics(c, sizes[c], vs, board, coefficients, min_views, outlier_sigma)
                  for c, vs in views.items()}
    rig = None
    if joint and len(views) > 1:
        observations = {}
        for c, res in intrinsics.items():
            for v in views[c]:
                if v.name in res.inliers:  # the corners the intrinsic solve kept: its outliers stay out
                    keep = res.inliers[v.name]
                    observations[(c, v.name)] = (v.detection.ids[keep], v.detection.corners[keep])
        rig = calibrate_rig(intrinsics, observations, board, refine_intrinsics=refine_intrinsics,
                            free_dist={3: [0, 2, 3], 4: [0, 1, 2, 3]}.get(coefficients))
    return Calibration(board, sizes, views, intrinsics, rig)


def split_halves(views: dict[str, list[View]]) -> tuple[dict[str, list[View]], dict[str, list[View]]]:
    """Disjoint halves of the captures (alternating by capture name) for cross-validation."""
    names = sorted({v.name for vs in views.values() for v in vs})
    first = set(names[::2])
    return ({c: [v for v in vs if v.name in first] for c, vs in views.items()},
            {c: [v for v in vs if v.name not in first] for c, vs in views.items()})


def projection_difference(a: Camera, b: Camera, step: int = 8) -> np.ndarray:
    """|b(a^-1(q)) - q| over a pixel grid: how far two intrinsic models disagree (mrcal's cross-validation
    diff, without the implied-rotation fit: both halves share the board frames' geometry)."""
    u, v = np.meshgrid(np.arange(0, a.width, step, dtype=float), np.arange(0, a.height, step, dtype=float))
    q = np.stack([u.ravel(), v.ravel()], -1)
    rays = a.unproject(q)
    qb = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), b.K, b.dist)[0].reshape(-1, 2)
    return np.linalg.norm(qb - q, axis=1).reshape(u.shape)


def cross_validate(views: dict[str, list[View]], sizes: dict[str, tuple[int, int]], board: BoardSpec,
                   coefficients: int, outlier_sigma: float) -> dict[str, np.ndarray]:
    halves = split_halves(views)
    out = {}
    for c in views:
        try:
            a = calibrate_intrinsics(c, sizes[c], halves[0][c], board, coefficients, 3, outlier_sigma).camera
            b = calibrate_intrinsics(c, sizes[c], halves[1][c], board, coefficients, 3, outlier_sigma).camera
        except CalibrationError:
            continue
        out[c] = projection_difference(a, b)
    return out
