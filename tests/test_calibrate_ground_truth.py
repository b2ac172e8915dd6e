"""The ground-truth metrics every calibration target rests on (`calibration.rig.ground_truth_errors`): a rig
perturbed by known amounts gives exactly those amounts back, and moving the whole rig (a choice of world frame)
counts for nothing."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from test_triangulate import ring_cameras

from calibration.camera import Camera
from calibration.poses import R_from_axis_angle, T_from_R_t
from calibration.rig import ground_truth_errors, ray_error_maps, world_alignment

ROTATED, MOVED, OPPOSITE, ZOOMED = "cam01", "cam02", "cam08", "cam04"
AXIS = np.array([0.6, -0.8, 0.0])  # ROTATED's turn, about an axis in its image plane (camera frame)


def truth_rig() -> dict[str, Camera]:
    """12 pinhole cameras on a 1 m ring, every focal length and principal point its own. The ring is point
    symmetric about its centre (cam08 = -cam02), which makes the perturbations below neutral to the alignment."""
    cameras = ring_cameras(12)
    for c in cameras:
        c.dist = np.zeros(4)
    assert np.allclose(cameras[8].centre, -cameras[2].centre, atol=1e-12)
    return {c.id: c for c in cameras}


def moved_rig(cameras: list[Camera], R_g: np.ndarray, g: np.ndarray) -> list[Camera]:
    """The same cameras in another world frame, x' = R_g x + g: what a calibration's own world choice does."""
    out = []
    for c in cameras:
        moved = copy.deepcopy(c)
        moved.R = c.R @ R_g.T
        moved.t = c.t - moved.R @ g
        out.append(moved)
    return out


GLOBAL = (R_from_axis_angle(np.radians(30) * np.array([1.0, 2.0, 3.0]) / np.sqrt(14)), np.array([0.3, -0.2, 1.5]))


def perturbed(truth: dict[str, Camera]) -> list[Camera]:
    """ROTATED turned 0.1 degrees about its own centre; MOVED and OPPOSITE 1 mm outwards (their shifts cancel
    in the centroid and in the alignment's rotation: the ring's centres are point symmetric, the shifts radial);
    ZOOMED's focal length (fx and fy) 0.5 % longer; then the whole rig in another world frame (GLOBAL)."""
    est = {k: copy.deepcopy(c) for k, c in truth.items()}
    c = est[ROTATED]
    centre = c.centre
    c.R = R_from_axis_angle(np.radians(0.1) * AXIS) @ c.R
    c.t = -c.R @ centre
    for k in (MOVED, OPPOSITE):
        centre = est[k].centre
        est[k].t = -est[k].R @ (centre * (1 + 0.001 / np.linalg.norm(centre)))
    est[ZOOMED].K = est[ZOOMED].K.copy()
    est[ZOOMED].K[[0, 1], [0, 1]] *= 1.005
    return moved_rig(list(est.values()), *GLOBAL)


def pinhole_rays(camera: Camera, scale: float = 1.0, step: int = 10) -> np.ndarray:
    """Unit rays (camera frame) of the ray_error_maps pixel grid through a pinhole camera whose focal length is
    scaled by `scale`: from K alone, not with Camera.unproject."""
    u, v = np.meshgrid(np.arange(0, camera.width, step, dtype=float), np.arange(0, camera.height, step, dtype=float))
    (fx, _, cx), (_, fy, cy) = camera.K[:2]
    rays = np.stack([(u - cx) / (fx * scale), (v - cy) / (fy * scale), np.ones_like(u)], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def test_known_perturbations_come_back_exactly():
    truth = truth_rig()
    est = perturbed(truth)
    errors = ground_truth_errors(est, truth)
    print({k: float(v) for k, v in errors.items()})
    assert errors["focal_err_pct"] == pytest.approx(0.5, abs=1e-9)
    assert errors["rot_err_deg"] == pytest.approx(0.1, abs=1e-7)
    assert errors["trans_err_mm"] == pytest.approx(1.0, abs=1e-7)
    maps = ray_error_maps(est, truth)
    # the turned camera's rays turn by 0.1 degrees where they are perpendicular to its axis (near the image centre),
    # less towards it; the zoomed camera's by nothing at the principal point, 0.099 degrees in a corner
    rays = pinhole_rays(truth[ROTATED])
    turned = angle_deg(rays, rays @ R_from_axis_angle(np.radians(0.1) * AXIS).T)
    zoomed = angle_deg(pinhole_rays(truth[ZOOMED]), pinhole_rays(truth[ZOOMED], 1.005))
    assert turned.max() == pytest.approx(0.1, abs=1e-5) and turned.min() < 0.095 and zoomed.max() > 0.09
    np.testing.assert_allclose(maps[ROTATED], turned, atol=1e-6)
    np.testing.assert_allclose(maps[ZOOMED], zoomed, atol=1e-6)
    for k in set(truth) - {ROTATED, ZOOMED}:
        assert maps[k].max() < 1e-5, k  # a moved centre leaves the directions as they were
    assert errors["ray_err_deg"] == pytest.approx(max(turned.max(), zoomed.max()), abs=1e-6)
    # the alignment found is the world frame the rig was moved into, nothing of the perturbations
    np.testing.assert_allclose(world_alignment(est, truth), np.linalg.inv(T_from_R_t(*GLOBAL)), atol=1e-12)


def test_a_rig_moved_as_a_whole_has_no_error():
    truth = truth_rig()
    errors = ground_truth_errors(moved_rig(list(truth.values()), *GLOBAL), truth)
    assert errors["focal_err_pct"] == 0 and errors["trans_err_mm"] < 1e-9
    assert errors["rot_err_deg"] < 1e-5 and errors["ray_err_deg"] < 1e-5  # arccos near 1: 1e-6 degrees of rounding


@pytest.mark.xfail(strict=True, reason="the alignment of two (or collinear) camera centres leaves the rotation about "
                                       "their line free: calibration/rig.py _alignment")
def test_a_stereo_pair_moved_as_a_whole_has_no_error():
    truth = truth_rig()
    pair = [truth["cam00"], truth["cam03"]]
    errors = ground_truth_errors(moved_rig(pair, *GLOBAL), truth)
    assert errors["rot_err_deg"] < 1e-5 and errors["trans_err_mm"] < 1e-9
