"""Multi-view triangulation with outlier rejection: world points from the distorted pixels at which C calibrated
cameras see them (the landmarks stage passes 68 landmarks x frames, flattened to N points; later stages reuse it).

- `triangulate_dlt`: the linear solve (DLT) on undistorted, normalised image coordinates, one batched SVD over
  the points.
- `triangulate`: the robust one. Every camera pair among a point's valid views proposes a point (two-view DLT);
  the proposal that the most views reproject onto within `threshold_px` wins (RANSAC over all pairs, exhaustive
  because C is small; scored with the pixel error linearised at each observation, which needs no cv2 call per
  proposal); the point is refitted on those views (DLT, then Gauss-Newton on the pixel reprojection error), its
  inliers re-evaluated once against the exact projection of the refitted point, and the points whose inliers
  changed refitted on them.

Conventions (docs/conventions.md): world-to-camera R, t; metres; pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from .camera import Camera
from .errors import CalibrationError

# Gauss-Newton from the DLT point takes two steps to this tolerance (each shrinks the step ~1000 times); the cap
# only bounds a bad start. 0.1 um is 1e-4 px at a metre: far below any pixel noise.
REFINE_ITERATIONS = 10
REFINE_STEP_TOLERANCE_M = 1e-7
# Step in normalised coordinates for the lens Jacobian: 1e-6 is about 1e-3 px, far above float rounding.
LENS_STEP = 1e-6


@dataclass
class Triangulation:
    """Triangulated points and how each camera's observation fits them."""

    points: np.ndarray  # (N, 3) world points, metres; NaN where fewer than min_views inlier views
    # (C, N) observation to projection distance in pixels; NaN where not observed, no point, or behind the camera
    reprojection_px: np.ndarray
    inliers: np.ndarray  # (C, N) bool: the views the final point was fitted to

    @property
    def views(self) -> np.ndarray:
        """(N,) the number of inlier views of each point."""
        return self.inliers.sum(axis=0)


def triangulate_dlt(cameras: list[Camera], pixels: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Linear triangulation of distorted pixels (C, N, 2) with per-view weights (C, N) (0 = not used): (N, 3) world
    points, NaN where fewer than 2 views have weight > 0. Pixels of unused views may be NaN."""
    pixels, weights = _checked(cameras, pixels, weights, "weights")
    used = weights > 0
    _check_finite(pixels, used, "weighted")
    rows = _dlt_rows(cameras, _normalised(cameras, pixels, used), used) * np.where(used, weights, 0.0)[..., None, None]
    return _dlt(rows, used)


def triangulate(cameras: list[Camera], pixels: np.ndarray, valid: np.ndarray, threshold_px: float = 4.0,
                min_views: int = 2, refine: bool = True) -> Triangulation:
    """Robust triangulation of distorted pixels (C, N, 2), observed where `valid` (C, N) (pixels may be NaN
    elsewhere). A view is an inlier when the point is in front of the camera and reprojects within `threshold_px`
    of the observation; points with fewer than `min_views` inlier views are NaN with no inliers. With `refine`,
    the DLT fit is polished by Gauss-Newton on the reprojection error in pixels."""
    pixels, valid = _checked(cameras, pixels, valid, "valid")
    valid = valid.astype(bool)
    if len(cameras) < 2:
        raise CalibrationError(f"triangulation needs at least 2 cameras, got {len(cameras)}")
    if threshold_px <= 0:
        raise CalibrationError(f"threshold_px must be positive, got {threshold_px}")
    if min_views < 2:
        raise CalibrationError(f"min_views must be at least 2 (one view is a ray, not a point), got {min_views}")
    _check_finite(pixels, valid, "valid")
    normalised = _normalised(cameras, pixels, valid)
    rows = _dlt_rows(cameras, normalised, valid)
    fitted = _enough(_consensus(cameras, normalised, valid, rows, threshold_px), min_views)
    points = _fit(cameras, pixels, rows, fitted, refine)
    errors = _reprojection_errors(cameras, pixels, valid, points)
    inliers = _enough(errors < threshold_px, min_views)
    # the re-evaluation may add or drop views: refit those points so that `inliers` are what they were fitted to
    changed = (inliers != fitted).any(axis=0)
    if changed.any():
        points[changed] = _fit(cameras, pixels[:, changed], rows[:, changed], inliers[:, changed], refine)
        errors[:, changed] = _reprojection_errors(cameras, pixels[:, changed], valid[:, changed], points[changed])
    return Triangulation(points, errors, inliers)


def _checked(cameras: list[Camera], pixels: np.ndarray, per_view: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """pixels as float (C, N, 2) and per_view (C, N), or CalibrationError naming the shapes."""
    pixels, per_view = np.asarray(pixels, dtype=np.float64), np.asarray(per_view)
    if pixels.ndim != 3 or pixels.shape[0] != len(cameras) or pixels.shape[2] != 2 or per_view.shape != pixels.shape[:2]:
        raise CalibrationError(f"triangulation needs pixels (C, N, 2) and {name} (C, N) for C = {len(cameras)} cameras; "
                               f"got pixels {pixels.shape} and {name} {per_view.shape}")
    return pixels, per_view


def _check_finite(pixels: np.ndarray, used: np.ndarray, name: str) -> None:
    """CalibrationError where an observation in use (C, N) has a non-finite pixel."""
    bad = used & ~np.isfinite(pixels).all(axis=-1)
    if bad.any():
        camera, point = np.argwhere(bad)[0]
        raise CalibrationError(f"{int(bad.sum())} {name} observations have non-finite pixels (first: camera {camera}, "
                               f"point {point}): leave them out")


def _normalised(cameras: list[Camera], pixels: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(C, N, 2) undistorted normalised image coordinates of the observations; 0 where not observed."""
    normalised = np.zeros(pixels.shape)
    for c, camera in enumerate(cameras):
        if observed[c].any():
            normalised[c, observed[c]] = camera.undistort_points(pixels[c, observed[c]])
    return normalised


def _dlt_rows(cameras: list[Camera], normalised: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(C, N, 2, 4) the DLT equations of each observation, x P3 - P1 and y P3 - P2 with P = [R | t]; zero rows
    where not observed."""
    P = np.stack([np.column_stack([camera.R, camera.t]) for camera in cameras])  # (C, 3, 4)
    rows = normalised[..., None] * P[:, None, None, 2] - P[:, None, :2]
    return np.where(observed[..., None, None], rows, 0.0)


def _dlt(rows: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(N, 3) the homogeneous least-squares solutions (batched SVD) of the DLT rows (C, N, 2, 4) of the used views
    (C, N); NaN under 2 views or at infinity."""
    C, N = used.shape
    A = np.where(used[..., None, None], rows, 0.0).transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    points = np.full((N, 3), np.nan)
    enough = used.sum(axis=0) >= 2
    X = np.linalg.svd(A[enough], full_matrices=False)[2][:, -1]
    points[enough] = X[:, :3] / np.where(X[:, 3:] != 0, X[:, 3:], np.nan)
    return points


def _consensus(cameras: list[Camera], normalised: np.ndarray, valid: np.ndarray, rows: np.ndarray,
               threshold_px: float) -> np.ndarray:
    """(C, N) inliers of the best two-view hypothesis per point: most views within threshold, then least error.

    The C (C - 1) / 2 hypotheses per point are scored with the pixel error linearised at each observation (the
    lens's Jacobian there), exact to first order where the threshold decides, so that scoring needs no cv2 call
    per hypothesis; the views that count are re-evaluated exactly once the point is refitted."""
    first, second = np.array(list(combinations(range(len(cameras)), 2))).T  # (P,) each
    # two-view DLT, inhomogeneous (w = 1): each view's normal equations once, a pair's are their sum. Arrays are
    # component-first, (3, P, N) and the like, so that the elementwise work below runs over contiguous memory.
    A, b = rows[..., :3], rows[..., 3]
    upper = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    equations = np.stack([np.sum(A[..., i] * A[..., j], axis=-1) for i, j in upper]  # the normal matrix's 6 entries
                         + [-np.sum(A[..., i] * b, axis=-1) for i in range(3)], axis=1)  # and its right side: (C, 9, N)
    both = valid[first] & valid[second]  # (P, N)
    pair = (equations[first] + equations[second]).transpose(1, 0, 2)  # (9, P, N)
    hypotheses = np.where(both, _solve_symmetric_3x3(pair[:6], pair[6:]), np.nan)  # (3, P, N)
    lenses = _lens_jacobians(cameras, normalised, valid)
    count = np.zeros(both.shape, dtype=int)
    summed_px = np.zeros(both.shape)
    for c, camera in enumerate(cameras):
        errors = _linearised_errors_px(camera, normalised[c], lenses[c], valid[c], hypotheses)
        inlier = errors < threshold_px
        count += inlier
        summed_px += np.where(inlier, errors, 0.0)
    summed_px[count < count.max(axis=0)] = np.inf
    best = hypotheses[:, summed_px.argmin(axis=0), np.arange(both.shape[1])]  # (3, N)
    return np.stack([_linearised_errors_px(camera, normalised[c], lenses[c], valid[c], best) < threshold_px
                     for c, camera in enumerate(cameras)])


def _solve_symmetric_3x3(upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """(3, ...) solutions of symmetric 3x3 systems, given by their upper triangles (6, ...: 00 01 02 11 12 22) and
    right sides (3, ...), by Cramer's rule, elementwise: for the 10^4 to 10^5 systems of the hypotheses several
    times faster than np.linalg.solve; NaN where singular."""
    a, b, c, d, e, f = upper
    # the adjugate, symmetric too
    a00, a01, a02, a11, a12, a22 = d * f - e * e, c * e - b * f, b * e - c * d, a * f - c * c, b * c - a * e, a * d - b * b
    det = a * a00 + b * a01 + c * a02
    r0, r1, r2 = rhs
    return np.stack([a00 * r0 + a01 * r1 + a02 * r2, a01 * r0 + a11 * r1 + a12 * r2,
                     a02 * r0 + a12 * r1 + a22 * r2]) / np.where(det != 0, det, np.nan)


def _lens_jacobians(cameras: list[Camera], normalised: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(C, N, 2, 2) d pixel / d normalised coordinates at each observation, by forward differences of
    Camera.project, one call per camera. The base is projected too rather than taken from the observed pixel, which
    an undistortion that did not converge (garbage far out in the corners) would not reproduce."""
    jacobians = np.zeros((*observed.shape, 2, 2))
    shifts = np.array([[[0, 0, 0]], [[LENS_STEP, 0, 0]], [[0, LENS_STEP, 0]]])
    for c, camera in enumerate(cameras):
        seen = normalised[c, observed[c]]
        if len(seen):
            in_camera = np.column_stack([seen, np.ones(len(seen))])[None] + shifts  # (3, M, 3), at depth 1
            px = camera.project(((in_camera - camera.t) @ camera.R).reshape(-1, 3)).reshape(3, -1, 2)
            jacobians[c, observed[c]] = (px[1:] - px[0]).transpose(1, 2, 0) / LENS_STEP
    return jacobians


def _linearised_errors_px(camera: Camera, normalised: np.ndarray, lens: np.ndarray, observed: np.ndarray,
                          points: np.ndarray) -> np.ndarray:
    """(..., N) approximate pixel distance between one camera's observations, normalised (N, 2) with their lens
    Jacobians (N, 2, 2), and points given component-first (3, ..., N): the lens Jacobian times the normalised
    offset; NaN where not observed, no point, or the point behind the camera."""
    x, y, z = np.tensordot(camera.R, points, axes=1) + camera.t.reshape(3, *(1,) * (points.ndim - 1))
    inverse_depth = 1 / np.where(z > 0, z, np.nan)  # NaN points compare False too
    dx = x * inverse_depth - normalised[:, 0]
    dy = y * inverse_depth - normalised[:, 1]
    du = lens[:, 0, 0] * dx + lens[:, 0, 1] * dy
    dv = lens[:, 1, 0] * dx + lens[:, 1, 1] * dy
    return np.where(observed, np.sqrt(du * du + dv * dv), np.nan)


def _enough(inliers: np.ndarray, min_views: int) -> np.ndarray:
    """inliers (C, N) with the points of fewer than min_views inlier views left with none."""
    return inliers & (inliers.sum(axis=0) >= min_views)


def _fit(cameras: list[Camera], pixels: np.ndarray, rows: np.ndarray, inliers: np.ndarray, refine: bool) -> np.ndarray:
    """(N, 3) points fitted to their inlier views: DLT, then Gauss-Newton on the pixel error if refine."""
    points = _dlt(rows, inliers)
    return _gauss_newton(cameras, pixels, inliers, points) if refine else points


def _gauss_newton(cameras: list[Camera], pixels: np.ndarray, inliers: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (N, 3) moved to minimise their squared pixel reprojection error over the inlier views (C, N)."""
    points = points.copy()
    moving = np.isfinite(points).all(axis=1)
    for _ in range(REFINE_ITERATIONS):
        if not moving.any():
            break
        H = np.zeros((len(points), 3, 3))
        g = np.zeros((len(points), 3))
        for c, camera in enumerate(cameras):
            use = inliers[c] & moving
            if use.any():
                projected, J = camera.project(points[use], jacobian=True)
                H[use] += np.einsum("nki,nkj->nij", J, J)
                g[use] += np.einsum("nki,nk->ni", J, pixels[c, use] - projected)
        # a tiny Levenberg term: one degenerate point (rays all but parallel) must not make the batched solve raise
        H[moving] += 1e-12 * np.trace(H[moving], axis1=1, axis2=2)[:, None, None] * np.eye(3)
        step = np.linalg.solve(H[moving], g[moving][..., None])[..., 0]
        points[moving] += step
        moving[moving] = np.abs(step).max(axis=1) > REFINE_STEP_TOLERANCE_M
    return points


def _reprojection_errors(cameras: list[Camera], pixels: np.ndarray, observed: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(C, N) pixel distance between observations (C, N, 2) and projections of points (N, 3); NaN where not
    observed, no point, or the point behind the camera."""
    return np.stack([_camera_errors(camera, pixels[c], observed[c], points) for c, camera in enumerate(cameras)])


def _camera_errors(camera: Camera, pixels: np.ndarray, observed: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) pixel distance between one camera's observations (N, 2) and the projections of points (N, 3); NaN where
    not observed, no point, or the point behind the camera (which cv2 would still project)."""
    errors = np.full(len(points), np.nan)
    use = observed & (points @ camera.R[2] + camera.t[2] > 0)  # NaN points compare False
    if use.any():
        errors[use] = np.linalg.norm(camera.project(points[use]) - pixels[use], axis=-1)
    return errors
