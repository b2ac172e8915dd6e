"""Calibration: real photos against OpenCV's own result and mrcal, the synthetic rig against ground truth,
exports that round-trip, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import facestudio, shared_dataset


@pytest.fixture(scope="module")
def stereo(tmp_path_factory) -> tuple[Path, dict]:
    data = shared_dataset("opencv-stereo-chessboard")
    out = tmp_path_factory.mktemp("stereo") / "out"
    lefts = sorted(str(p) for p in data.glob("left*.jpg"))
    rights = sorted(str(p) for p in data.glob("right*.jpg"))
    proc = facestudio("calibrate-images", "--board", "chessboard:9x6:1m", "--out", str(out), "--outlier-sigma", "0",
                      "--compare-mrcal", "--pair", *lefts, "--right", *rights)
    return out, json.loads(proc.stdout)


def test_opencv_backend_reproduces_opencv_on_the_left_camera(tmp_path):
    data = shared_dataset("opencv-stereo-chessboard")
    lefts = sorted(str(p) for p in data.glob("left*.jpg"))
    five = json.loads(facestudio("calibrate-images", "--board", "chessboard:9x6:1m", "--out", str(tmp_path / "a"),
                                 "--coefficients", "5", "--outlier-sigma", "0", *lefts).stdout)["cameras"]["camera"]
    assert five["fx"] == pytest.approx(536.0735, abs=0.01)  # OpenCV's own calibration of these 13 images
    assert five["cx"] == pytest.approx(342.3705, abs=0.01)
    assert five["rms_px"] == pytest.approx(0.4087, abs=0.001)


def test_eight_coefficients_stereo_and_mrcal(stereo):
    out, summary = stereo
    left = summary["cameras"]["left"]
    assert left["fx"] == pytest.approx(536.07, rel=0.002) and left["rms_px"] == pytest.approx(0.41, abs=0.015)
    t = np.array(summary["stereo"]["t_right_from_left"])
    np.testing.assert_allclose(t, [-3.344, 0.042, 0.053], atol=0.02)  # squares: the pair's relative pose
    assert summary["stereo"]["rotation_deg"] < 1.0
    mrcal_fx = summary["mrcal"]["fx"][0]
    assert abs(mrcal_fx / left["fx"] - 1) < 0.01  # mrcal agrees on the focal length within 1 %
    assert summary["mrcal"]["method"] == "mrcal.optimize"  # seeded with the OpenCV solution
    assert summary["mrcal"]["rms_px"] / 2**0.5 < 0.15  # per coordinate, as mrcal counts it, after its outlier rejection
    assert (out / "report" / "crossvalidation.png").exists() and (out / "report" / "residuals.png").exists()
    assert (out / "report" / "opencv_vs_mrcal.png").exists()


def test_mrcal_tool_and_module_agree_on_the_left_camera(monkeypatch):
    """The mrcal-calibrate-cameras tool (its own initialisation) and mrcal.optimize seeded from OpenCV."""
    from calibration import mrcal_backend
    from calibration.boards import parse_board
    from calibration.mrcal_backend import calibrate_mrcal, seed_from
    from calibration.solve import CameraImages, calibrate, detect_all

    board = parse_board("chessboard:9x6:1m")
    images = [CameraImages("left", {p.name: p for p in sorted(shared_dataset("opencv-stereo-chessboard").glob("left*.jpg"))})]
    views, sizes, _ = detect_all(images, board)
    cal = calibrate(views, sizes, board, 8, 0)
    tool = calibrate_mrcal(views, board, sizes["left"], float(cal.cameras[0].K[0, 0]), "LENSMODEL_OPENCV8")
    module = calibrate_mrcal(views, board, sizes["left"], float(cal.cameras[0].K[0, 0]), "LENSMODEL_OPENCV8", seed_from(cal))
    assert (tool.method, module.method) == ("mrcal-calibrate-cameras", "mrcal.optimize")
    assert tool.cameras[0].K[0, 0] == pytest.approx(533.85, abs=0.1)  # measured with mrcal 2.2 (the figure)
    assert module.cameras[0].K[0, 0] == pytest.approx(tool.cameras[0].K[0, 0], rel=0.002)
    assert module.rms == pytest.approx(tool.rms, rel=0.1) and module.outliers == pytest.approx(tool.outliers, abs=8)
    monkeypatch.setattr(mrcal_backend, "module_available", lambda: False)  # no python3-mrcal: the seed is unused
    fallback = calibrate_mrcal(views, board, sizes["left"], float(cal.cameras[0].K[0, 0]), "LENSMODEL_OPENCV8", seed_from(cal))
    assert fallback.method == "mrcal-calibrate-cameras" and fallback.cameras[0].K[0, 0] == pytest.approx(533.85, abs=0.1)


def test_exports_round_trip(stereo):
    from calibration.exports import read_cameramodel, read_cameras_json, read_colmap, read_opencv_yaml

    out, _ = stereo
    base = read_cameras_json(out / "cameras.json")
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(-2, 2, 50), rng.uniform(8, 30, 50)])
    for other in (read_opencv_yaml(out / "cameras.yaml"), read_colmap(out / "colmap"),
                  [read_cameramodel(out / f"{c.id}.cameramodel", c.id) for c in base]):
        for a, b in zip(base, other):
            assert a.id == b.id
            np.testing.assert_allclose(b.project(points), a.project(points), atol=1e-6)
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert sorted(img.name for img in rec.images.values()) == ["left.png", "right.png"]
    cam = rec.cameras[1]
    assert cam.model.name == "FULL_OPENCV" and cam.params[0] == pytest.approx(base[0].K[0, 0])


def test_camera_jacobian_matches_finite_differences():
    from calibration.camera import Camera

    cam = Camera("c", 640, 480, np.array([[800.0, 0, 320], [0, 805, 240], [0, 0, 1]]),
                 np.array([-0.2, 0.05, 0.001, -0.002, 0.01]),
                 cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0], np.array([0.05, -0.02, 0.3]))
    pts = np.array([[0.1, 0.05, 1.2], [-0.2, 0.1, 1.0]])
    px, J = cam.project(pts, jacobian=True)
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        numeric = (cam.project(pts + d) - cam.project(pts - d)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, k], numeric, atol=1e-3)
    rays = cam.unproject(px)
    cam_pts = pts @ cam.R.T + cam.t
    np.testing.assert_allclose(rays, cam_pts / np.linalg.norm(cam_pts, axis=1, keepdims=True), atol=1e-9)


def test_synthetic_rig_against_ground_truth(tiny):
    from stages.capture.session import Session

    art = tiny.artifact("calibrate")
    m = json.loads((art / "manifest.json").read_text())["metrics"]
    print("tiny rig:", {k: round(v, 4) for k, v in m.items()})
    assert m["cameras"] == 6 and m["rms_px"] < 0.2
    # The tiny preset has 24 captures (the demo has 200): bounds at 1.5x the worst of four draws of its
    # protocol (focal 0.08 %, rotation 0.24 deg, centres 0.51 mm, rays 0.035 deg; docs/stages/calibrate.md)
    assert m["focal_err_pct"] < 0.2 and m["rot_err_deg"] < 0.4 and m["trans_err_mm"] < 0.8 and m["ray_err_deg"] < 0.06
    # mrcal, seeded from that solution, on the same detections: a joint solve of its own, as good
    assert m["mrcal_rms_px"] < 0.1 and m["mrcal_focal_err_pct"] < 0.2 and m["mrcal_rot_err_deg"] < 0.4
    assert m["mrcal_trans_err_mm"] < 0.8 and m["mrcal_ray_err_deg"] < 0.06
    cameras = json.loads((art / "cameras.json").read_text())["cameras"]
    assert {c["id"] for c in cameras} == set(Session.load(tiny.artifact("capture")).cameras)
    assert {c["model"] for c in cameras} == {"opencv4"}  # the preset solves k1 k2 p1 p2
    assert sorted(p.name for p in (art / "mrcal").iterdir()) == sorted(f"{c['id']}.cameramodel" for c in cameras)
    blocks = json.loads((art / "report" / "report.json").read_text())["blocks"]
    assert {b["file"] for b in blocks if b["kind"] == "image"} == {"residuals.png", "coverage.png", "rig.png",
                                                                   "crossvalidation.png", "opencv_vs_mrcal.png",
                                                                   "ray_errors.png"}


def test_demo_rig_meets_the_ground_truth_targets():
    """The demo's 12 cameras and 120 board captures (rendered and detected here, without the performance)."""
    from calibration.rig import ground_truth_errors
    from calibration.solve import calibrate
    from stages.calibrate.synthetic_rig import rig_captures

    rig = rig_captures(Path(__file__).resolve().parents[1] / "datasets" / "demo.yaml")
    cal = calibrate(rig.views, rig.sizes, rig.board, rig.coefficients)
    errors = ground_truth_errors(cal.cameras, {c.id: c for c in rig.cameras})
    print("demo rig:", {k: round(v, 4) for k, v in errors.items()}, "rms", round(cal.rig.rms, 4))
    assert cal.rig.rms < 0.1
    assert errors["focal_err_pct"] < 0.2 and errors["rot_err_deg"] < 0.05 and errors["trans_err_mm"] < 0.5
    assert errors["ray_err_deg"] < 0.02


def _images(tmp_path: Path, n: int) -> list[str]:
    data = shared_dataset("opencv-stereo-chessboard")
    return sorted(str(p) for p in data.glob("left*.jpg"))[:n]


def test_too_few_captures(tmp_path):
    proc = facestudio("calibrate-images", "--board", "chessboard:9x6:1m", "--out", str(tmp_path / "o"), *_images(tmp_path, 3),
                      check=False)
    assert proc.returncode == 2 and "camera camera: only 3 usable board captures (need 4" in proc.stderr


def test_differing_image_sizes(tmp_path):
    images = _images(tmp_path, 6)
    small = tmp_path / "left99.jpg"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(images[0]), (320, 240)))
    proc = facestudio("calibrate-images", "--board", "chessboard:9x6:1m", "--out", str(tmp_path / "o"), *images, str(small),
                      check=False)
    assert proc.returncode == 2 and f"{small}: 320x240, but the other images of camera camera are 640x480" in proc.stderr


def test_unknown_board_spec(tmp_path):
    proc = facestudio("calibrate-images", "--board", "charuco:5x7:40mm", "--out", str(tmp_path / "o"), *_images(tmp_path, 5),
                      check=False)
    assert proc.returncode == 2 and "board spec 'charuco:5x7:40mm'" in proc.stderr and "examples:" in proc.stderr


def test_fronto_parallel_views_are_degenerate():
    from calibration.boards import Detection, parse_board
    from calibration.errors import CalibrationError
    from calibration.intrinsics import View, calibrate_intrinsics

    board = parse_board("chessboard:9x6:25mm")
    obj = board.object_points()
    views = []
    for k in range(6):  # the board seen straight on, only shifted and scaled
        px = obj[:, :2] * (2000 + 100 * k) + np.array([100 + 20 * k, 80 + 10 * k])
        views.append(View(f"{k}", Detection(np.arange(len(obj)), px)))
    with pytest.raises(CalibrationError, match="every board view is fronto-parallel"):
        calibrate_intrinsics("cam", (640, 480), views, board)


def test_disconnected_rig():
    from calibration.errors import CalibrationError
    from calibration.rig import spanning_tree

    assert spanning_tree(["a", "b", "c"], {("a", "b"): 5, ("a", "c"): 1, ("b", "c"): 3}) == [("a", "b"), ("b", "c")]
    with pytest.raises(CalibrationError, match="camera c never shares a board capture with a, b"):
        spanning_tree(["a", "b", "c"], {("a", "b"): 5, ("a", "c"): 0, ("b", "c"): 0})


def test_a_view_with_its_corners_on_one_line_is_left_out():
    """A partial detection along one row of the board has no homography (it crashed Zhang's initialisation)."""
    from calibration.boards import Detection, parse_board
    from calibration.intrinsics import View, calibrate_intrinsics

    board = parse_board("chessboard:9x6:25mm")
    obj = board.object_points()
    K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    views = []
    for k in range(8):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        tvec = np.array([-0.1, -0.06, 0.6]) + rng.uniform(-0.03, 0.03, 3)
        px = cv2.projectPoints(obj, rvec, tvec, K, np.zeros(5))[0].reshape(-1, 2) + rng.normal(0, 0.05, (len(obj), 2))
        ids = np.arange(len(obj)) if k else np.arange(9)  # view 0: the first row only
        views.append(View(f"{k}", Detection(ids, px[ids])))
    result = calibrate_intrinsics("cam", (640, 480), views, board, coefficients=4)
    assert result.views == [f"{k}" for k in range(1, 8)]
    assert result.camera.K[0, 0] == pytest.approx(800, rel=0.01) and result.rms < 0.1
    assert result.camera.model == "opencv4"  # the model that was solved: k1 k2 p1 p2
    three = calibrate_intrinsics("cam", (640, 480), views, board, coefficients=3).camera
    assert three.model == "opencv4" and three.dist[1] == 0  # k1 p1 p2 is the 4-coefficient model with k2 = 0


def test_a_cameramodel_of_mrcals_own_lens_models_is_refused_by_name(tmp_path):
    from calibration.errors import CalibrationError
    from calibration.exports import read_cameramodel

    model = tmp_path / "cam.cameramodel"
    model.write_text("{'lensmodel': 'LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=100',\n"
                     f" 'intrinsics': [{', '.join(['1.0'] * (4 + 2 * 16 * 12))}], 'imagersize': [640, 480]}}\n")
    with pytest.raises(CalibrationError, match="lens model 'LENSMODEL_SPLINED_STEREOGRAPHIC.*mrcal-convert-lensmodel"):
        read_cameramodel(model)
    model.write_text("{'lensmodel': 'LENSMODEL_OPENCV4', 'intrinsics': [500, 500, 320, 240, 0.1, 0, 0, 0],"
                     " 'imagersize': [640, 480]}\n")
    cam = read_cameramodel(model, "c")
    assert cam.K[0, 0] == 500 and cam.dist.tolist() == [0.1, 0, 0, 0] and (cam.width, cam.height) == (640, 480)


def _camera(coefficients: int):
    from calibration.camera import Camera
    from calibration.poses import R_from_axis_angle

    dist = np.array([-0.21, 0.08, 0.0012, -0.0007, 0.015, 0.3, -0.05, 0.02, 0.001, -0.002, 0.0005, 0.0003, 0.004,
                     -0.003])[:coefficients]
    return Camera("c", 640, 480, np.array([[800.0, 0, 319.2], [0, 801.5, 241.7], [0, 0, 1]]), dist,
                  R_from_axis_angle(np.array([0.1, -0.2, 0.05])), np.array([0.05, -0.02, 0.3]))


@pytest.mark.parametrize("coefficients, lensmodel", [(4, "LENSMODEL_OPENCV4"), (5, "LENSMODEL_OPENCV5"),
                                                     (8, "LENSMODEL_OPENCV8"), (12, "LENSMODEL_OPENCV12")])
def test_cameramodel_keeps_the_solved_lens_model(tmp_path, coefficients, lensmodel):
    from calibration.exports import read_cameramodel, write_cameramodel

    camera = _camera(coefficients)
    write_cameramodel(tmp_path / "c.cameramodel", camera)
    assert f"'lensmodel':  '{lensmodel}'" in (tmp_path / "c.cameramodel").read_text()
    back = read_cameramodel(tmp_path / "c.cameramodel")
    assert back.model == camera.model == f"opencv{coefficients}"
    np.testing.assert_allclose(back.dist, camera.dist, rtol=1e-14)
    np.testing.assert_allclose(back.K, camera.K, rtol=1e-14)
    np.testing.assert_allclose(back.T_cam_world, camera.T_cam_world, atol=1e-14)


def test_a_tilted_sensor_has_no_cameramodel(tmp_path):
    """mrcal has no OpenCV 14 (tilted sensor): with a zero tilt it is the 12 exactly, otherwise refused by name."""
    from calibration.errors import CalibrationError
    from calibration.exports import read_cameramodel, write_cameramodel

    level = _camera(14)
    level.dist[12:] = 0
    write_cameramodel(tmp_path / "level.cameramodel", level)
    np.testing.assert_array_equal(read_cameramodel(tmp_path / "level.cameramodel").dist, level.dist[:12])
    with pytest.raises(CalibrationError, match="tilted.cameramodel: mrcal has no lens model for camera c's opencv14"):
        write_cameramodel(tmp_path / "tilted.cameramodel", _camera(14))
