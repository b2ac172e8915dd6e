"""68 landmarks in every camera of a run of frames: boxes, predictions, triangulation, confidence.

Per frame: a box in each camera, then the predictor in it, then one robust triangulation of every
landmark from all cameras (calibration.triangulate: RANSAC over camera pairs, refit on the inliers).
Boxes come from the head of the frame before (its triangulated points projected into each camera)
and, at the start of a run or after the head was lost, from dlib's HOG detector, whose frontal-only
boxes the pretrained model turns into points and so into boxes of the predictor's own convention.
A camera where neither gives a box (a profile view the detector misses) gets one from the points the
other cameras triangulated. Every box's source is recorded.

Confidence of a point in a view: whether the view is an inlier of its triangulation, times
exp(-(r / sigma)^2 / 2) of its reprojection error r, times how squarely the camera faces the face
(the cosine between the face's normal and the direction to the camera, clipped at 0): a camera that
sees the face edge-on gets a low weight, not a wrong point with full weight.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calibration.camera import Camera
from calibration.triangulate import triangulate
from stages.landmark_predictor.ert import N_POINTS, FaceDetector, Predictor

BOX_SOURCES = ("none", "hog", "previous", "projected")
MIN_POINTS_TO_FOLLOW = 20  # triangulated landmarks a frame needs for its head to give the next frame's boxes


def box_offsets(samples: int, jitter: float) -> np.ndarray:
    """(samples, 3) shifts in x and y and changes of scale of a box, as fractions of its size: the box itself first,
    then seeded draws within +-jitter, the same for every frame (so chunks stand alone and reruns repeat)."""
    offsets = np.random.default_rng(0).uniform(-jitter, jitter, (samples, 3))
    offsets[0] = 0.0
    return offsets


def predict_averaged(predictor: Predictor, image: np.ndarray, box: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(68, 2) the mean of the predictor's points in the box moved and scaled by each of `offsets` (box_offsets).
    A regression-tree cascade starts from the mean shape placed in its box, and its error depends on where: the
    errors of nearby boxes are partly independent, and their mean is closer to the face than any one of them."""
    left, top, width, height = box
    points = [predictor.predict(image, np.array([left + (dx - grow / 2) * width, top + (dy - grow / 2) * height,
                                                 width * (1 + grow), height * (1 + grow)]))
              for dx, dy, grow in offsets]
    return np.mean(points, axis=0)


@dataclass
class FrameLandmarks:
    """A run of T frames in C cameras."""

    points: np.ndarray  # (T, C, 68, 2) pixels, NaN where the camera had no box
    confidence: np.ndarray  # (T, C, 68) in [0, 1]
    boxes: np.ndarray  # (T, C, 4) left, top, width, height; NaN without a box
    box_source: np.ndarray  # (T, C) int8 index into BOX_SOURCES
    points3d: np.ndarray  # (T, 68, 3) world, NaN where fewer than two views agree
    reprojection_px: np.ndarray  # (T, C, 68)
    inliers: np.ndarray  # (T, C, 68) bool

    @classmethod
    def empty(cls, frames: int, cameras: int) -> FrameLandmarks:
        nan = np.full
        return cls(nan((frames, cameras, N_POINTS, 2), np.nan), np.zeros((frames, cameras, N_POINTS)),
                   nan((frames, cameras, 4), np.nan), np.zeros((frames, cameras), np.int8),
                   nan((frames, N_POINTS, 3), np.nan), nan((frames, cameras, N_POINTS), np.nan),
                   np.zeros((frames, cameras, N_POINTS), bool))


def project_all(cameras: list[Camera], points3d: np.ndarray) -> np.ndarray:
    """(68, 3) world points, NaN allowed -> (C, 68, 2) pixels, NaN where the point is."""
    out = np.full((len(cameras), len(points3d), 2), np.nan)
    ok = np.isfinite(points3d).all(axis=1)
    for c, cam in enumerate(cameras):
        cam_z = points3d[ok] @ cam.R[2] + cam.t[2]
        px = cam.project(points3d[ok])
        px[cam_z <= 0] = np.nan  # behind the camera
        out[c, ok] = px
    return out


def boxes_from_projection(predictor: Predictor, projected: np.ndarray, sizes: list[tuple[int, int]]) -> np.ndarray:
    """(C, 68, 2) projected points -> (C, 4) boxes in the predictor's convention; NaN where the face is
    not in the image (fewer than half its points inside)."""
    finite = np.isfinite(projected).all(axis=-1)
    wh = np.array(sizes, dtype=float)[:, None, :]
    inside = finite & (projected >= 0).all(axis=-1) & (projected < wh).all(axis=-1)
    boxes = np.full((len(projected), 4), np.nan)
    usable = inside.sum(axis=1) >= N_POINTS // 2
    if usable.any():
        # points that did not triangulate take the face's centre, which leaves the extent as it is
        filled = np.where(finite[..., None], projected, np.nanmean(projected, axis=1, keepdims=True))
        boxes[usable] = predictor.convention.box(filled[usable])
    return boxes


def facing(points3d: np.ndarray, cameras: list[Camera], seen: np.ndarray) -> np.ndarray:
    """(C,) cosine between the face's normal and the direction to each camera, clipped at 0.

    The normal is that of the plane through the eye line (36-45) and the nose-bridge-to-chin line
    (27-8), oriented towards the cameras that saw the face (seen: (C,) bool)."""
    key = points3d[[36, 45, 27, 8]]
    if not np.isfinite(key).all():
        return np.zeros(len(cameras))
    normal = np.cross(key[1] - key[0], key[3] - key[2])
    normal /= np.linalg.norm(normal)
    centre = np.nanmean(points3d, axis=0)
    towards = np.array([cam.centre - centre for cam in cameras])
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    cosine = towards @ normal
    if seen.any() and cosine[seen].mean() < 0:
        cosine = -cosine
    return np.clip(cosine, 0.0, 1.0)


def view_confidence(points3d: np.ndarray, reprojection_px: np.ndarray, inliers: np.ndarray, cameras: list[Camera],
                    sigma_px: float) -> np.ndarray:
    """(C, 68) confidence of each view of each landmark (see the module's docstring)."""
    fit = np.exp(-0.5 * np.nan_to_num(reprojection_px / sigma_px, nan=np.inf) ** 2)
    return inliers * fit * facing(points3d, cameras, inliers.any(axis=1))[:, None]


def faces_in_image(image: np.ndarray, detector: FaceDetector, predictor: Predictor, bootstrap: Predictor,
                   most: int | None = None) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """(detector box, score, 68 points) of each face the detector finds, the best first.

    The bootstrap predictor (trained on the detector's boxes) places the points first; a predictor of
    another box convention then runs in its own box around them."""
    boxes, scores = detector.detect(image)
    out = []
    for box, score in list(zip(boxes, scores))[:most]:
        points = bootstrap.predict(image, box)
        if predictor is not bootstrap:
            points = predictor.predict(image, predictor.convention.box(points))
        out.append((box, float(score), points))
    return out


def locate_landmarks(image: Callable[[int, int], np.ndarray], frames: int, cameras: list[Camera], predictor: Predictor,
                     bootstrap: Predictor, detector: FaceDetector, threshold_px: float = 4.0, sigma_px: float = 2.0,
                     refine_passes: int = 0, offsets: np.ndarray | None = None) -> FrameLandmarks:
    """Landmarks for frames 0..frames-1 of one take; image(t, c) gives the RGB frame t of camera c.

    bootstrap is the predictor for the detector's boxes (the pretrained model); it may be `predictor`.
    offsets (box_offsets): the refine passes' points are the mean over these moves of their box.
    """
    offsets = np.zeros((1, 3)) if offsets is None else offsets
    C = len(cameras)
    sizes = [(cam.width, cam.height) for cam in cameras]
    out = FrameLandmarks.empty(frames, C)
    previous: np.ndarray | None = None
    for t in range(frames):
        images = [image(t, c) for c in range(C)]
        pts = out.points[t]
        if previous is not None:
            boxes = boxes_from_projection(predictor, project_all(cameras, previous), sizes)
            for c in np.flatnonzero(np.isfinite(boxes).all(axis=1)):
                out.boxes[t, c], out.box_source[t, c] = boxes[c], BOX_SOURCES.index("previous")
                pts[c] = predictor.predict(images[c], boxes[c])
        else:
            for c in range(C):
                faces = faces_in_image(images[c], detector, predictor, bootstrap, most=1)
                if faces:
                    out.boxes[t, c], _, pts[c] = faces[0]
                    out.box_source[t, c] = BOX_SOURCES.index("hog")
        tri = _triangulate(cameras, pts, threshold_px)
        missing = ~np.isfinite(pts).all(axis=(1, 2))
        if missing.any() and tri.triangulated >= MIN_POINTS_TO_FOLLOW:
            boxes = boxes_from_projection(predictor, project_all(cameras, tri.points), sizes)
            for c in np.flatnonzero(missing & np.isfinite(boxes).all(axis=1)):
                out.boxes[t, c], out.box_source[t, c] = boxes[c], BOX_SOURCES.index("projected")
                pts[c] = predictor.predict(images[c], boxes[c])
            tri = _triangulate(cameras, pts, threshold_px)
        for _ in range(refine_passes):
            boxes = boxes_from_projection(predictor, project_all(cameras, tri.points), sizes)
            for c in np.flatnonzero(np.isfinite(boxes).all(axis=1)):
                pts[c] = predict_averaged(predictor, images[c], boxes[c], offsets)
            tri = _triangulate(cameras, pts, threshold_px)
        out.points3d[t], out.reprojection_px[t], out.inliers[t] = tri.points, tri.reprojection_px, tri.inliers
        out.confidence[t] = view_confidence(tri.points, tri.reprojection_px, tri.inliers, cameras, sigma_px)
        previous = tri.points if tri.triangulated >= MIN_POINTS_TO_FOLLOW else None
    return out


@dataclass
class _Tri:
    points: np.ndarray
    reprojection_px: np.ndarray
    inliers: np.ndarray

    @property
    def triangulated(self) -> int:
        """Landmarks that triangulated."""
        return int(np.isfinite(self.points).all(axis=1).sum())


def _triangulate(cameras: list[Camera], pts: np.ndarray, threshold_px: float) -> _Tri:
    valid = np.isfinite(pts).all(axis=-1)
    if valid.any(axis=1).sum() < 2:
        C = len(cameras)
        return _Tri(np.full((N_POINTS, 3), np.nan), np.full((C, N_POINTS), np.nan), np.zeros((C, N_POINTS), bool))
    result = triangulate(cameras, pts, valid, threshold_px=threshold_px)
    return _Tri(result.points, result.reprojection_px, result.inliers)
