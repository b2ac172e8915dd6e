"""Multi-view triangulation: a ring of 12 distorting cameras around a cube of points, exact and noisy pixels, a
camera of garbage, points seen too rarely, the linear solve against the robust one, and bad shapes."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.triangulate import triangulate, triangulate_dlt

NOISE_PX = 0.5


def ring_cameras(count: int = 12, radius_m: float = 1.0) -> list[Camera]:
    """Cameras on a ring around the origin (heights wobbling a little), looking at it, world y up."""
    cameras = []
    for k, angle in enumerate(np.linspace(0, 2 * np.pi, count, endpoint=False)):
        centre = np.array([radius_m * np.sin(angle), 0.1 * np.cos(3 * angle), radius_m * np.cos(angle)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross([0.0, -1.0, 0.0], forward)  # x = y cross z, with the camera's y down: minus world up
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        K = np.array([[1000.0 + 5 * k, 0, 320.0 + k], [0, 998.0 + 5 * k, 240.0 - k], [0, 0, 1]])
        dist = np.array([-0.12, 0.05, 1e-3, -5e-4])
        cameras.append(Camera(f"cam{k:02d}", 640, 480, K, dist, R, -R @ centre))
    return cameras


@pytest.fixture(scope="module")
def scene() -> tuple[list[Camera], np.ndarray, np.ndarray, np.ndarray]:
    """cameras, 68 points in a 0.15 m cube, their exact pixels (12, 68, 2), and 0.5 px Gaussian noise."""
    cameras = ring_cameras()
    rng = np.random.default_rng(7)
    points = rng.uniform(-0.075, 0.075, (68, 3))
    pixels = np.stack([camera.project(points) for camera in cameras])
    assert ((pixels > 0) & (pixels < [640, 480])).all()  # every point in every image
    return cameras, points, pixels, rng.normal(0, NOISE_PX, pixels.shape)


def rms_m(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Root mean square 3-D distance, metres."""
    return float(np.sqrt(np.mean(np.sum((estimate - truth) ** 2, axis=1))))


def test_exact_and_noisy_pixels(scene):
    cameras, points, pixels, noise = scene
    valid = np.ones(pixels.shape[:2], bool)
    exact = triangulate(cameras, pixels, valid)
    assert np.abs(exact.points - points).max() < 1e-6
    assert exact.inliers.all() and (exact.views == 12).all() and np.nanmax(exact.reprojection_px) < 1e-4

    noisy = triangulate(cameras, pixels + noise, valid)
    assert noisy.inliers.all()  # 4 px is 8 sigma
    assert rms_m(noisy.points, points) < 0.5e-3
    # the mean distance of 2-D Gaussian noise is sigma sqrt(pi / 2), a little less after the fit
    assert NOISE_PX / 2 < np.mean(noisy.reprojection_px[noisy.inliers]) < NOISE_PX * 2
    # Gauss-Newton minimises the pixel error: never worse than the DLT it starts from
    unrefined = triangulate(cameras, pixels + noise, valid, refine=False)
    assert np.sum(noisy.reprojection_px**2) <= np.sum(unrefined.reprojection_px**2)


def test_a_camera_of_noise_is_rejected(scene):
    cameras, points, pixels, noise = scene
    valid = np.ones(pixels.shape[:2], bool)
    clean = triangulate(cameras, pixels + noise, valid)
    corrupted = pixels + noise
    corrupted[3] = np.random.default_rng(11).uniform([0, 0], [640, 480], (68, 2))
    result = triangulate(cameras, corrupted, valid)
    assert np.mean(~result.inliers[3]) > 0.95
    assert np.delete(result.inliers, 3, axis=0).all()
    assert rms_m(result.points, points) < 2 * rms_m(clean.points, points)
    assert np.all(np.nan_to_num(result.reprojection_px[3][~result.inliers[3]], nan=np.inf) >= 4.0)


def test_points_seen_too_rarely(scene):
    cameras, points, pixels, _ = scene
    rng = np.random.default_rng(3)
    valid = rng.random(pixels.shape[:2]) < 0.5
    valid[:, :10] = False
    valid[np.arange(10) % 12, np.arange(10)] = True  # points 0-9: one view each
    valid[:, 10:15] = False  # points 10-14: none
    valid[:2, 15] = True
    valid[2:, 15] = False  # point 15: exactly two views
    shown = np.where(valid[..., None], pixels, np.nan)
    result = triangulate(cameras, shown, valid)
    assert np.isnan(result.points[:15]).all() and not result.inliers[:, :15].any()
    assert np.isnan(result.reprojection_px[:, :15]).all()
    assert (result.views[15:] == valid[:, 15:].sum(axis=0)).all() and (result.views[:15] == 0).all()
    assert np.abs(result.points[15:] - points[15:]).max() < 1e-6
    assert np.isnan(result.reprojection_px[~valid]).all()
    three = triangulate(cameras, shown, valid, min_views=3)
    assert np.isnan(three.points[15]).all() and three.views[15] == 0


def test_dlt_matches_and_ignores_zero_weight(scene):
    cameras, points, pixels, noise = scene
    weights = np.ones(pixels.shape[:2])
    dlt = triangulate_dlt(cameras, pixels, weights)
    robust = triangulate(cameras, pixels, weights > 0)
    assert np.abs(dlt - robust.points).max() < 1e-6 and np.abs(dlt - points).max() < 1e-6

    weights[0] = 0
    garbage = pixels + noise
    garbage[0] = np.nan  # never read: weight 0
    without_first = triangulate_dlt(cameras[1:], garbage[1:], weights[1:])
    np.testing.assert_allclose(triangulate_dlt(cameras, garbage, weights), without_first, atol=1e-12)
    assert rms_m(without_first, points) < 0.5e-3
    only_first = np.zeros(pixels.shape[:2])
    only_first[0] = 1
    assert np.isnan(triangulate_dlt(cameras, pixels, only_first)).all()  # one view is not enough


def test_bad_shapes_name_them(scene):
    cameras, _, pixels, _ = scene
    with pytest.raises(CalibrationError, match=r"pixels \(12, 68, 2\) and valid \(12, 67\)"):
        triangulate(cameras, pixels, np.ones((12, 67), bool))
    with pytest.raises(CalibrationError, match=r"C = 11 cameras; got pixels \(12, 68, 2\)"):
        triangulate(cameras[:11], pixels, np.ones((12, 68), bool))
    with pytest.raises(CalibrationError, match=r"weights \(12, 68, 2\)"):
        triangulate_dlt(cameras, pixels, np.ones((12, 68, 2)))
    with pytest.raises(CalibrationError, match="non-finite"):
        triangulate(cameras, np.full(pixels.shape, np.nan), np.ones((12, 68), bool))
