"""Calibration: real photos against OpenCV's own result and mrcal, board images rendered from known cameras
(always there, unlike ../shared) against their truth, the synthetic rig against ground truth, exports read by
COLMAP's own reader, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import facestudio, shared_dataset

from calibration.boards import parse_board
from calibration.camera import Camera
from calibration.poses import R_from_axis_angle, T_from_R_t

# ---- board images rendered from known cameras: the fixture of the tests that need images, not OpenCV's ----

PX_PER_M, MARGIN = 4000, 0.02  # the board texture: 100 texels a 25 mm square, a 2 cm white margin
RENDERED_BOARD = "chessboard:9x6:25mm"
BACKGROUND = 96  # grey


def pixel_rays(camera: Camera, supersample: int) -> np.ndarray:
    """(H s, W s, 3) undistorted camera-frame directions (x, y, 1) of a supersampled pixel grid (pixel centres at
    integers, docs/conventions.md): computed once per camera, what each sample sees then depends on the pose only."""
    u = (np.arange(camera.width * supersample) + 0.5) / supersample - 0.5
    v = (np.arange(camera.height * supersample) + 0.5) / supersample - 0.5
    xy = camera.undistort_points(np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)).reshape(len(v), len(u), 2)
    return np.concatenate([xy, np.ones((*xy.shape[:2], 1))], -1)


def render_board(texture: np.ndarray, rays: np.ndarray, T_cam_board: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The printed board (BoardSpec.image, the project's own drawing) seen by a camera: each sample's ray met with
    the board plane (a homography of normalised coordinates), the texture sampled there, the samples averaged."""
    XY = rays @ np.linalg.inv(T_cam_board[:3][:, [0, 1, 3]]).T  # ray -> board (X, Y, 1) of the plane Z = 0
    XY = XY[..., :2] / XY[..., 2:]
    maps = ((XY + MARGIN) * PX_PER_M - 0.5).astype(np.float32)  # texel i's centre is at (i + 0.5) / PX_PER_M - MARGIN
    img = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float(BACKGROUND))
    s = rays.shape[0] // size[1]
    return np.round(img.reshape(size[1], s, size[0], s).mean((1, 3))).astype(np.uint8)


def rendered_pair_cameras() -> tuple[Camera, Camera]:
    """A stereo pair with known lenses (k1 k2 p1 p2): the left camera is the world, the right 10 cm to its right,
    turned by 1.7 degrees."""
    left = Camera("left", 640, 480, np.array([[600.0, 0, 322.0], [0, 601.0, 238.5], [0, 0, 1]]),
                  np.array([-0.15, 0.05, 0.001, -0.0005]))
    R = R_from_axis_angle(np.array([0.002, -0.03, 0.004]))
    right = Camera("right", 640, 480, np.array([[610.0, 0, 318.0], [0, 609.0, 242.0], [0, 0, 1]]),
                   np.array([-0.12, 0.03, -0.0008, 0.0006]), R, -R @ np.array([0.1, 0.002, -0.003]))
    return left, right


def rendered_board_poses(cameras: list[Camera], n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n poses T_world_board of RENDERED_BOARD, tilted up to 30 degrees, 35-50 cm away, every corner 15 px
    inside every camera's image (the chessboard detector needs the whole board)."""
    board = parse_board(RENDERED_BOARD)
    obj, (w, h) = board.object_points(), board.size
    poses = []
    while len(poses) < n:
        R = R_from_axis_angle(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)]))
        centre = np.array([rng.uniform(-0.06, 0.16), rng.uniform(-0.08, 0.08), rng.uniform(0.35, 0.5)])
        T = T_from_R_t(R, centre - R @ np.array([w / 2, h / 2, 0]))
        world = obj @ T[:3, :3].T + T[:3, 3]
        if all((c.project(world) > 15).all() and (c.project(world) < np.array([c.width, c.height]) - 15).all()
               for c in cameras):
            poses.append(T)
    return poses


def write_rendered_captures(folder: Path, cameras: list[Camera], poses: list[np.ndarray], blank: tuple[str, ...] = (),
                            supersample: int = 2) -> dict[str, dict[str, Path]]:
    """folder/calib/<camera>/<NNN>.png, one image per board pose and camera (capture NNN: the pose's index), and per
    name in `blank` an image of the empty background; returns camera -> capture -> path."""
    texture = parse_board(RENDERED_BOARD).image(PX_PER_M, MARGIN).astype(np.float32)
    out: dict[str, dict[str, Path]] = {}
    for cam in cameras:
        (folder / "calib" / cam.id).mkdir(parents=True, exist_ok=True)
        rays, out[cam.id] = pixel_rays(cam, supersample), {}
        for n, T_world_board in enumerate(poses):
            out[cam.id][f"{n:03d}"] = folder / "calib" / cam.id / f"{n:03d}.png"
            cv2.imwrite(str(out[cam.id][f"{n:03d}"]), render_board(texture, rays, cam.T_cam_world @ T_world_board,
                                                                  (cam.width, cam.height)))
        for name in blank:
            out[cam.id][name] = folder / "calib" / cam.id / f"{name}.png"
            cv2.imwrite(str(out[cam.id][name]), np.full((cam.height, cam.width), BACKGROUND, np.uint8))
    return out


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[tuple[Camera, Camera], list[np.ndarray], dict[str, dict[str, Path]]]:
    """The rendered pair's truth, its 12 board poses, and its images (capture 099: no board in either camera)."""
    cameras = rendered_pair_cameras()
    poses = rendered_board_poses(list(cameras), 12, np.random.default_rng(1))
    return cameras, poses, write_rendered_captures(tmp_path_factory.mktemp("rendered"), list(cameras), poses, blank=("099",))


@pytest.fixture(scope="module")
def rendered_cli(rendered, tmp_path_factory) -> tuple[Path, dict]:
    """`facestudio calibrate-images` on the rendered pair, as on OpenCV's (4 coefficients: the truth's model)."""
    _, _, files = rendered
    out = tmp_path_factory.mktemp("rendered-cli") / "out"
    proc = facestudio("calibrate-images", "--board", RENDERED_BOARD, "--out", str(out), "--coefficients", "4", "--compare-mrcal",
                      "--pair", *map(str, files["left"].values()), "--right", *map(str, files["right"].values()))
    return out, json.loads(proc.stdout)


def test_rendered_corners_are_where_the_cameras_project_them(rendered):
    """The generated fixture itself: the detector finds every corner where the true camera projects it (no bias)."""
    from calibration.boards import detect

    cameras, poses, files = rendered
    board = parse_board(RENDERED_BOARD)
    errors = []
    for cam in cameras:
        for n, T in enumerate(poses):
            det = detect(board, cv2.imread(str(files[cam.id][f"{n:03d}"]), cv2.IMREAD_GRAYSCALE))
            assert len(det) == 54
            errors.append(det.corners - cam.project(board.object_points()[det.ids] @ T[:3, :3].T + T[:3, 3]))
        assert len(detect(board, cv2.imread(str(files[cam.id]["099"]), cv2.IMREAD_GRAYSCALE))) == 0
    errors = np.concatenate(errors)
    print("rendered corners: rms", np.sqrt((errors**2).sum(1).mean()), "mean", errors.mean(0), "worst", np.abs(errors).max())
    assert np.sqrt((errors**2).sum(1).mean()) < 0.08 and np.abs(errors.mean(0)).max() < 0.01 and np.abs(errors).max() < 0.3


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


def opencv_reference() -> dict:
    """OpenCV's own calibration of its stereo sample (5 coefficients, stereoCalibrate with the intrinsics fixed)."""
    return json.loads((shared_dataset("opencv-stereo-chessboard") / "reference_calibration_computed.json").read_text())


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(np.asarray(R, float))[0])))


def test_eight_coefficients_stereo_and_mrcal(stereo):
    out, summary = stereo
    ref = opencv_reference()
    # 8 coefficients against OpenCV's 5, left / right: measured fx 535.83 / 542.19 against 536.07 / 542.35 (0.05 % /
    # 0.03 %), fy 0.07 % / 0.03 % off, cx, cy within 0.5 px; the RMS must not rise (the 8-coefficient model holds the
    # 5): 0.3994 / 0.4575 against 0.4087 / 0.4586 px
    for side in ("left", "right"):
        cam, K = summary["cameras"][side], np.array(ref[side]["K"])
        assert cam["fx"] == pytest.approx(K[0, 0], rel=1e-3) and cam["fy"] == pytest.approx(K[1, 1], rel=1e-3), side
        assert cam["cx"] == pytest.approx(K[0, 2], abs=1.0) and cam["cy"] == pytest.approx(K[1, 2], abs=1.0), side
        assert ref[side]["rms_px"] - 0.015 < cam["rms_px"] <= ref[side]["rms_px"], side
    assert summary["cameras"]["right"]["fx"] == pytest.approx(542.35, abs=0.5)  # the README's figure
    # the pair's relative pose (squares); OpenCV's: T = (-3.344, 0.042, 0.053), 0.312 degrees; measured here
    # (-3.341, 0.041, 0.063) and 0.328 degrees, 0.042 degrees from OpenCV's rotation: the left principal point moved
    # by 0.5 px with the 8 coefficients (0.05 degrees at f = 536 px). A rotation turned the wrong way is 0.62 off.
    t = np.array(summary["stereo"]["t_right_from_left"])
    np.testing.assert_allclose(t, ref["stereo_fix_intrinsic"]["T_squares"], atol=0.02)
    R_ref = np.array(ref["stereo_fix_intrinsic"]["R"])
    assert summary["stereo"]["rotation_deg"] == pytest.approx(rotation_deg(R_ref), abs=0.03)
    left, right = json.loads((out / "cameras.json").read_text())["cameras"]
    np.testing.assert_array_equal(left["R"], np.eye(3))  # the left camera is the world
    np.testing.assert_array_equal(left["t"], np.zeros(3))
    np.testing.assert_allclose(right["t"], t, rtol=1e-12)
    assert rotation_deg(np.array(right["R"]) @ R_ref.T) < 0.08
    mrcal_fx = summary["mrcal"]["fx"][0]
    assert abs(mrcal_fx / summary["cameras"]["left"]["fx"] - 1) < 0.01  # mrcal agrees on the focal length within 1 %
    assert summary["mrcal"]["method"] == "mrcal.optimize"  # seeded with the OpenCV solution
    assert summary["mrcal"]["rms_px"] / 2**0.5 < 0.15  # per coordinate, as mrcal counts it, after its outlier rejection
    assert (out / "report" / "crossvalidation.png").exists() and (out / "report" / "residuals.png").exists()
    assert (out / "report" / "opencv_vs_mrcal.png").exists()


def test_calibrate_images_finds_the_rendered_pair(rendered, rendered_cli):
    """The command on images of known cameras (no ../shared needed): intrinsics, the pair's pose, the capture with
    no board named, the figures."""
    (left, right), _, _ = rendered
    out, summary = rendered_cli
    # measured: fx, fy within 0.03 %, cx, cy within 0.64 px (12 captures of a board filling a fifth of the image
    # leave the principal point the least certain), RMS 0.065 / 0.060 px (the renderer's corners: 0.065 px)
    for truth in (left, right):
        cam = summary["cameras"][truth.id]
        assert cam["fx"] == pytest.approx(truth.K[0, 0], rel=1e-3) and cam["fy"] == pytest.approx(truth.K[1, 1], rel=1e-3)
        assert cam["cx"] == pytest.approx(truth.K[0, 2], abs=1.5) and cam["cy"] == pytest.approx(truth.K[1, 2], abs=1.5)
        assert cam["rms_px"] < 0.1 and cam["views"] == 12
        assert cam["no_corners"] == ["099"]  # listed, not dropped silently
    # the right camera in the left camera's frame: measured 0.2 mm and 0.06 degrees off
    np.testing.assert_allclose(summary["stereo"]["t_right_from_left"], right.t, atol=1e-3)
    assert summary["stereo"]["rotation_deg"] == pytest.approx(rotation_deg(right.R), abs=0.15)
    published = json.loads((out / "cameras.json").read_text())["cameras"]
    assert rotation_deg(np.array(published[1]["R"]) @ right.R.T) < 0.15
    assert summary["mrcal"]["method"] == "mrcal.optimize" and summary["mrcal"]["fx"] == pytest.approx([600, 610], rel=2e-3)
    assert {p.name for p in (out / "report").glob("*.png")} >= {"crossvalidation.png", "residuals.png", "coverage.png",
                                                                  "rig.png", "opencv_vs_mrcal.png"}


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


def assert_colmap_holds(folder: Path, cameras: list[Camera]) -> None:
    """A COLMAP model read by COLMAP's own reader (pycolmap), checked against the cameras themselves, not through
    the project's reader (which shares the writer's conventions): FULL_OPENCV params fx fy cx+0.5 cy+0.5 k1 k2 p1 p2
    k3 k4 k5 k6 (COLMAP's pixel centres are at +0.5), each image's pose the camera's R and t (world to camera), and
    COLMAP's projection of points in view the camera's, plus 0.5 px."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    images = {img.name: img for img in rec.images.values()}
    assert sorted(images) == sorted(f"{c.id}.png" for c in cameras)
    rng = np.random.default_rng(0)
    for c in cameras:
        img = images[f"{c.id}.png"]
        cam = rec.cameras[img.camera_id]
        assert cam.model.name == "FULL_OPENCV" and (cam.width, cam.height) == (c.width, c.height)
        dist = np.zeros(8)
        dist[:len(c.dist)] = c.dist
        np.testing.assert_allclose(cam.params, [c.K[0, 0], c.K[1, 1], c.K[0, 2] + 0.5, c.K[1, 2] + 0.5, *dist],
                                   rtol=1e-11, atol=1e-14)
        pose = img.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), c.R, atol=1e-11)
        np.testing.assert_allclose(pose.translation, c.t, atol=1e-11)
        np.testing.assert_allclose(img.projection_center(), c.centre, atol=1e-10)
        pixels = rng.uniform([0, 0], [c.width, c.height], (50, 2))
        cam_points = c.unproject(pixels) * rng.uniform(0.3, 3, (50, 1))
        world = (cam_points - c.t) @ c.R  # x_cam = R x_world + t
        colmap_px = cam.img_from_cam(np.column_stack([world, np.ones(50)]) @ pose.matrix().T)
        np.testing.assert_allclose(colmap_px, c.project(world) + 0.5, atol=1e-6)
        np.testing.assert_allclose(colmap_px, pixels + 0.5, atol=1e-6)


@pytest.mark.parametrize("calibration", ["rendered_cli", "stereo"])
def test_exports_round_trip(calibration, request):
    """Every export of `calibrate-images` projects as cameras.json does; the COLMAP one as COLMAP reads it."""
    from calibration.exports import read_cameramodel, read_cameras_json, read_colmap, read_opencv_yaml

    out, _ = request.getfixturevalue(calibration)
    base = read_cameras_json(out / "cameras.json")
    assert [c.id for c in base] == ["left", "right"]
    rng = np.random.default_rng(0)
    for c in base:  # points in front of each camera, where its distortion is meant to hold
        cam_points = c.unproject(rng.uniform([0, 0], [c.width, c.height], (50, 2))) * rng.uniform(0.3, 30, (50, 1))
        points = (cam_points - c.t) @ c.R
        for other in (read_opencv_yaml(out / "cameras.yaml"), read_colmap(out / "colmap"),
                      [read_cameramodel(out / f"{b.id}.cameramodel", b.id) for b in base]):
            (same,) = [o for o in other if o.id == c.id]
            np.testing.assert_allclose(same.project(points), c.project(points), atol=1e-6)
    assert_colmap_holds(out / "colmap", base)


@pytest.mark.parametrize("coefficients", [4, 5, 8])
def test_colmap_export_as_colmap_reads_it(tmp_path, coefficients):
    """Cameras turned and placed away from the origin (a sign or order error in R, t, the quaternion or the
    half-pixel shift shows), each lens model that FULL_OPENCV holds."""
    from calibration.exports import write_colmap

    cameras = [_camera(coefficients), _camera(coefficients)]
    cameras[1].id, cameras[1].R, cameras[1].t = "d", R_from_axis_angle(np.array([-0.4, 2.5, 0.3])), np.array([0.4, 0.1, 1.5])
    write_colmap(tmp_path / "colmap", cameras)
    assert_colmap_holds(tmp_path / "colmap", cameras)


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


def _images(rendered, n: int) -> list[str]:
    """n rendered board images of one camera (OpenCV's sample is not needed to refuse bad input)."""
    return [str(p) for p in list(rendered[2]["left"].values())[:n]]


def test_too_few_captures(tmp_path, rendered):
    proc = facestudio("calibrate-images", "--board", RENDERED_BOARD, "--out", str(tmp_path / "o"), *_images(rendered, 3),
                      check=False)
    assert proc.returncode == 2 and "camera camera: only 3 usable board captures (need 4" in proc.stderr


def test_differing_image_sizes(tmp_path, rendered):
    images = _images(rendered, 6)
    small = tmp_path / "left99.jpg"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(images[0]), (320, 240)))
    proc = facestudio("calibrate-images", "--board", RENDERED_BOARD, "--out", str(tmp_path / "o"), *images, str(small),
                      check=False)
    assert proc.returncode == 2 and f"{small}: 320x240, but the other images of camera camera are 640x480" in proc.stderr


def test_unknown_board_spec(tmp_path, rendered):
    proc = facestudio("calibrate-images", "--board", "charuco:5x7:40mm", "--out", str(tmp_path / "o"), *_images(rendered, 5),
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
