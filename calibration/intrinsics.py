"""Intrinsic calibration of one camera from board detections: OpenCV's calibrateCamera with outlier
rejection (views, then points), per-view and per-point residuals kept for the report."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .boards import BoardSpec, Detection
from .camera import Camera
from .errors import CalibrationError

# Coefficients of the OpenCV model: 3 = k1 p1 p2, 4 = k1 k2 p1 p2 (the rest fixed at 0, for narrow lenses
# whose higher terms are not observable and only overfit), 5 = + k3, 8 = rational, 12 = + thin prism, 14 = + tilt.
# OpenCV has no 3-coefficient model: a solve of 3 is kept as the 4 (k1 0 p1 p2), which holds it exactly.
FLAGS = {3: cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3, 4: cv2.CALIB_FIX_K3, 5: 0, 8: cv2.CALIB_RATIONAL_MODEL,
         12: cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL,
         14: cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL}
MIN_CORNERS = 6


@dataclass
class View:
    """One image's detections: `name` identifies the capture (the same name = the same instant)."""

    name: str
    detection: Detection


@dataclass
class IntrinsicResult:
    camera: Camera
    views: list[str]  # the views used, after outlier rejection
    rvecs: list[np.ndarray]  # OpenCV's board-to-camera (rvec, tvec), per used view
    tvecs: list[np.ndarray]
    residuals: dict[str, np.ndarray]  # view -> (N, 2) observed - projected, inliers only
    points: dict[str, np.ndarray]  # view -> (N, 2) the observed pixels those residuals belong to
    inliers: dict[str, np.ndarray]  # view -> boolean mask over its detection: the corners kept
    rejected_views: list[str]
    rejected_points: int

    @property
    def rms(self) -> float:
        r = np.concatenate(list(self.residuals.values()))
        return float(np.sqrt((r**2).sum(1).mean()))

    @property
    def worst(self) -> float:
        return float(max(np.linalg.norm(r, axis=1).max() for r in self.residuals.values()))


def spans_plane(board: BoardSpec, ids: np.ndarray) -> bool:
    """Whether the corners `ids` leave one line of the board: collinear points give no homography."""
    xy = board.object_points()[ids, :2]
    return len(xy) >= 3 and bool(np.linalg.svd(xy - xy.mean(0), compute_uv=False)[1] > 0.25 * board.square)


def check_not_degenerate(camera_id: str, views: list[View], board: BoardSpec) -> None:
    """All views fronto-parallel (homographies close to similarities) leave focal length unobservable."""
    obj = board.object_points()
    tilts = []
    for v in views:
        H, _ = cv2.findHomography(obj[v.detection.ids, :2], v.detection.corners)
        if H is None:
            continue
        H = H / H[2, 2]
        tilts.append(np.linalg.norm(H[2, :2]) * max(board.size))
    if tilts and max(tilts) < 0.02:
        raise CalibrationError(f"camera {camera_id}: every board view is fronto-parallel "
                               f"(largest perspective tilt {max(tilts):.3f}): "
                               "the focal length cannot be recovered; record captures with the board tilted 30-45 degrees")


def calibrate_intrinsics(camera_id: str, size: tuple[int, int], views: list[View], board: BoardSpec,
                         coefficients: int = 8, min_views: int = 4, outlier_sigma: float = 4.0) -> IntrinsicResult:
    usable = [v for v in views if len(v.detection) >= MIN_CORNERS and spans_plane(board, v.detection.ids)]
    if len(usable) < min_views:
        raise CalibrationError(f"camera {camera_id}: only {len(usable)} usable board captures (need {min_views}, each with "
                               f">= {MIN_CORNERS} corners, not all on one line); record more captures with the board filling "
                               "different parts of the image")
    check_not_degenerate(camera_id, usable, board)
    obj_all = board.object_points().astype(np.float32)
    masks = {v.name: np.ones(len(v.detection), bool) for v in usable}
    rejected_views: list[str] = []
    for _ in range(3):
        active = [v for v in usable if v.name not in rejected_views]
        objs = [obj_all[v.detection.ids[masks[v.name]]] for v in active]
        imgs = [v.detection.corners[masks[v.name]].astype(np.float32) for v in active]
        # Zhang's closed-form focal from the views' homographies: a guess of max(w, h) lets the solve
        # run off to a wrong minimum with narrow lenses (seen on a demo camera, f = 1150 px at 400 px)
        K0 = cv2.initCameraMatrix2D(objs, imgs, size)
        flags = FLAGS[coefficients]
        if board.kind == "charuco" or coefficients > 5:
            flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        # calibrateCamera solves at least 5 coefficients (k3 fixed at 0 for 3 and 4); the camera keeps the
        # model that was solved, so that its exports name it (LENSMODEL_OPENCV4, not 5)
        _, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, size, K0, np.zeros(max(coefficients, 5)),
                                                       flags=flags, criteria=criteria)
        dist = dist.ravel()[:max(coefficients, 4)]
        residuals, points = {}, {}
        for v, o, im, r, t in zip(active, objs, imgs, rvecs, tvecs):
            proj = cv2.projectPoints(o.astype(np.float64), r, t, K, dist)[0].reshape(-1, 2)
            points[v.name] = im.astype(np.float64)
            residuals[v.name] = points[v.name] - proj
        all_r = np.concatenate([np.linalg.norm(r, axis=1) for r in residuals.values()])
        sigma = 1.4826 * np.median(all_r) + 1e-9
        changed = False
        if outlier_sigma <= 0:
            break
        for v in active:
            err = np.linalg.norm(residuals[v.name], axis=1)
            idx = np.nonzero(masks[v.name])[0]
            bad = err > outlier_sigma * sigma + 0.1
            if bad.any():
                masks[v.name][idx[bad]] = False
                changed = True
            kept = v.detection.ids[masks[v.name]]
            if (len(kept) < MIN_CORNERS or not spans_plane(board, kept)) and v.name not in rejected_views:
                rejected_views.append(v.name)
        if not changed:
            break
    camera = Camera(camera_id, size[0], size[1], K, dist)
    result = IntrinsicResult(camera, [v.name for v in active], [r.ravel() for r in rvecs], [t.ravel() for t in tvecs],
                             residuals, points, {v.name: masks[v.name] for v in active if v.name not in rejected_views},
                             rejected_views,
                             int(sum((~m).sum() for m in masks.values())))
    camera.rms_px = result.rms
    return result
