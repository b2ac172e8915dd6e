"""The ground-truth metrics every calibration target rests on (`calibration.rig.ground_truth_errors`): a rig
perturbed by known amounts gives exactly those amounts back, and moving the whole rig (a choice of world frame)
counts for nothing, a stereo pair's or a line of cameras' too; a rig off one line aligns as it always did."""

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


def three_on_a_line(truth: dict[str, Camera]) -> dict[str, Camera]:
    """cam00, cam06 and a third camera (cam03's lens and rotation) at their midpoint: centres on one line."""
    middle = copy.deepcopy(truth["cam03"])
    middle.id = "mid"
    middle.t = -middle.R @ ((truth["cam00"].centre + truth["cam06"].centre) / 2)
    return {c.id: c for c in (truth["cam00"], truth["cam06"], middle)}


@pytest.mark.parametrize("cameras", ["pair", "line"])
def test_a_stereo_pair_or_a_line_moved_as_a_whole_has_no_error(cameras):
    """Two centres, or centres on one line, leave the rotation about their line free: the cameras' axes fix it."""
    truth = truth_rig()
    rig = {"pair": {k: truth[k] for k in ("cam00", "cam03")}, "line": three_on_a_line(truth)}[cameras]
    errors = ground_truth_errors(moved_rig(list(rig.values()), *GLOBAL), rig)
    assert errors["focal_err_pct"] == 0 and errors["trans_err_mm"] < 1e-9
    assert errors["rot_err_deg"] < 1e-5 and errors["ray_err_deg"] < 1e-5
    np.testing.assert_allclose(world_alignment(moved_rig(list(rig.values()), *GLOBAL), rig),
                               np.linalg.inv(T_from_R_t(*GLOBAL)), atol=1e-12)


def alignment_of_the_centres(estimate: list[Camera], truth: dict[str, Camera]) -> np.ndarray:
    """world_alignment as it was before the collinear case (the Kabsch fit of the centres alone), verbatim: what
    every preset's metrics were measured with."""
    ce = np.array([c.centre for c in estimate])
    cg = np.array([truth[c.id].centre for c in estimate])
    me, mg = ce.mean(0), cg.mean(0)
    U, _, Vt = np.linalg.svd((ce - me).T @ (cg - mg))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    A = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, mg - A @ me
    return T


def preset_rig(name: str) -> dict[str, Camera]:
    """The true cameras of a dataset preset (datasets/<name>.yaml), as calibrate's ground truth draws them."""
    from pathlib import Path

    import yaml

    from stages.capture.studio import make_camera_rig
    from stages.capture.synthetic import SyntheticSpec

    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "datasets" / f"{name}.yaml").read_text())["params"]
    spec = SyntheticSpec.model_validate(params["capture"]["synthetic"])
    return {c.id: c for c in make_camera_rig(spec.studio, np.random.default_rng(params["capture"].get("seed", 0)))}


@pytest.mark.parametrize("rig", ["ring", "demo", "studio", "tiny"])
def test_a_rig_off_one_line_aligns_on_its_centres_alone_bit_for_bit(rig):
    """The 12-camera ring perturbed (and each preset's rig), every centre moved by up to a millimetre: the same
    alignment, to the bit, as the centres' Kabsch fit (the tracking metrics on the 12-camera demo rest on it)."""
    truth = truth_rig() if rig == "ring" else preset_rig(rig)
    est = perturbed(truth) if rig == "ring" else moved_rig(list(truth.values()), *GLOBAL)
    rng = np.random.default_rng(3)
    for c in est:
        c.t = c.t + rng.uniform(-1e-3, 1e-3, 3)
    T = world_alignment(est, truth)
    np.testing.assert_array_equal(T, alignment_of_the_centres(est, truth))
    assert np.abs(T - np.linalg.inv(T_from_R_t(*GLOBAL))).max() > 1e-6  # not the move alone: the noise counts
