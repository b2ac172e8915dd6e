"""What docs/stages/calibrate.md promises, each where it is implemented: the mrcal tool's 10-camera limit and
the per-camera fallback, the failed-comparison rule and the captures without corners in the stage's report and
in calibrate-images' report.html, no COLMAP export (rather than an approximate one) of a lens model it cannot
hold, the 12- and 14-coefficient lens models, and the `:legacy` ChArUco layout."""

from __future__ import annotations

import copy
import json
import logging
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_calibrate import (
    RENDERED_BOARD,
    pixel_rays,
    render_board,
    rendered_board_poses,
    rendered_pair_cameras,
    write_rendered_captures,
)

from calibration import mrcal_backend
from calibration.boards import Detection, detect, parse_board
from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.intrinsics import View, calibrate_intrinsics
from calibration.mrcal_backend import MAX_CAMERAS, MrcalResult, calibrate_mrcal
from calibration.poses import R_from_axis_angle, T_from_R_t

# ---- mrcal-calibrate-cameras: at most 10 cameras, then one solve per camera ----


def test_the_mrcal_tool_refuses_eleven_cameras(tmp_path):
    """MAX_CAMERAS is the tool's own limit: 10 globs pass its count check, 11 do not."""
    if shutil.which(mrcal_backend.TOOL) is None:
        pytest.skip(f"{mrcal_backend.TOOL} is not installed (make setup installs mrcal)")
    (tmp_path / "corners.vnl").write_text("# filename x y level\n")

    def tool(cameras: int) -> str:
        cmd = [mrcal_backend.TOOL, "--corners-cache", str(tmp_path / "corners.vnl"), "--lensmodel", "LENSMODEL_OPENCV4",
               "--focal", "600", "--object-spacing", "0.025", "--object-width-n", "9", "--object-height-n", "6",
               "--imagersize", "640", "480", "--outdir", str(tmp_path), *(f"cam{k:03d}-*.png" for k in range(cameras))]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0  # an empty corners file is no calibration either way
        return proc.stdout + proc.stderr

    assert MAX_CAMERAS == 10
    assert "too many cameras" in tool(MAX_CAMERAS + 1)
    assert "too many cameras" not in tool(MAX_CAMERAS)


def _fake_solves(monkeypatch) -> list[tuple[str, list[str]]]:
    """Record the calls calibrate_mrcal makes: ('tool' | 'module', camera ids); each camera's result is made
    from its index k: rms 0.1 k, k + 1 outliers of 100 k points, worst k."""
    calls: list[tuple[str, list[str]]] = []

    def tool(views, board, size, focal, lensmodel):
        calls.append(("tool", list(views)))
        cams = [Camera(c, *size, np.diag([focal, focal, 1.0]), np.zeros(4)) for c in views]
        k = int(next(iter(views))[1:])
        return MrcalResult(cams, 0.1 * k, float(k), k + 1, 100 * k, f"log {k}")

    def module(views, board, lensmodel, seed, T_world_board):
        calls.append(("module", [c.id for c in seed]))
        return MrcalResult(seed, 0.05, 0.2, 0, 1000, "module", method="mrcal.optimize")

    monkeypatch.setattr(mrcal_backend, "_solve", tool)
    monkeypatch.setattr(mrcal_backend, "_solve_seeded", module)
    return calls


def _views(n: int) -> dict[str, list[View]]:
    return {f"c{k + 1}": [View("000", Detection(np.zeros(0, np.int64), np.zeros((0, 2))))] for k in range(n)}


def test_more_than_ten_cameras_are_solved_one_by_one_by_the_tool(monkeypatch):
    calls = _fake_solves(monkeypatch)
    board = parse_board(RENDERED_BOARD)
    ten = calibrate_mrcal(_views(10), board, (640, 480), 600.0, "LENSMODEL_OPENCV4")
    assert calls == [("tool", [f"c{k}" for k in range(1, 11)])] and ten.joint  # one joint solve of all ten
    calls.clear()
    eleven = calibrate_mrcal(_views(11), board, (640, 480), 600.0, "LENSMODEL_OPENCV4")
    assert calls == [("tool", [f"c{k}"]) for k in range(1, 12)]  # each camera alone, in order
    assert not eleven.joint and eleven.method == "mrcal-calibrate-cameras"  # intrinsics only: no extrinsics
    assert [c.id for c in eleven.cameras] == [f"c{k}" for k in range(1, 12)]
    k = np.arange(1, 12)
    assert eleven.points == (100 * k).sum() and eleven.outliers == (k + 1).sum() and eleven.worst == 11
    # the RMS over every camera's corners, as one solve would count it
    assert eleven.rms == pytest.approx(np.sqrt(((0.1 * k) ** 2 * 100 * k).sum() / (100 * k).sum()), rel=1e-12)


def test_a_seed_goes_to_the_module_whatever_the_count_and_without_it_to_the_tool(monkeypatch):
    calls = _fake_solves(monkeypatch)
    board = parse_board(RENDERED_BOARD)
    seed = ([Camera(f"c{k}", 640, 480, np.diag([600.0, 600.0, 1.0]), np.zeros(4)) for k in range(1, 13)], {})
    monkeypatch.setattr(mrcal_backend, "module_available", lambda: True)
    result = calibrate_mrcal(_views(12), board, (640, 480), 600.0, "LENSMODEL_OPENCV4", seed)
    assert calls == [("module", [f"c{k}" for k in range(1, 13)])] and result.joint and result.method == "mrcal.optimize"
    calls.clear()
    monkeypatch.setattr(mrcal_backend, "module_available", lambda: False)  # no python3-mrcal: the seed is unused
    result = calibrate_mrcal(_views(12), board, (640, 480), 600.0, "LENSMODEL_OPENCV4", seed)
    assert calls == [("tool", [f"c{k}"]) for k in range(1, 13)] and not result.joint


# ---- the stage: captures without corners in its report; a failed mrcal comparison reported, not published; ----
# ---- no colmap/ where FULL_OPENCV cannot hold the lens model ----


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    """A capture artifact of the rendered pair (session.json, calib/, ground_truth/cameras.json): 8 board captures
    per camera, and capture 099 of the left camera an image without the board."""
    from stages.capture.session import Session

    folder = tmp_path_factory.mktemp("capture")
    cameras = rendered_pair_cameras()
    files = write_rendered_captures(folder, list(cameras), rendered_board_poses(list(cameras), 8, np.random.default_rng(2)),
                                    blank=("099",))
    (folder / "calib" / "right" / "099.png").unlink()
    Session("actor", 25.0, "m", 1.0, ("left", "right"), (640, 480), RENDERED_BOARD, {},
            {"left": tuple(f"{n}.png" for n in files["left"]),
             "right": tuple(f"{n}.png" for n in files["right"] if n != "099")}).save(folder)
    (folder / "ground_truth").mkdir()
    (folder / "ground_truth" / "cameras.json").write_text(json.dumps({"cameras": [c.to_json() for c in cameras]}))
    return folder


def run_stage(capture: Path, out: Path, **params):
    from pipeline.context import InputArtifact, Progress, StageContext
    from stages.calibrate import run

    out.mkdir()
    ctx = StageContext("calibrate", {"coefficients": 4, "cross_validate": False, **params},
                       {"capture": InputArtifact("capture", "k", "d", capture)}, {}, out, logging.getLogger("test"),
                       Progress())
    run(ctx)
    return ctx


def blocks(ctx, title: str) -> list[dict]:
    return [b for b in ctx.report.blocks if b.get("title") == title]


def test_the_stage_lists_the_captures_without_corners(capture, tmp_path):
    """The real stage (OpenCV, the joint rig, the seeded mrcal comparison, the figures) on the rendered pair."""
    ctx = run_stage(capture, tmp_path / "out")
    (missing,) = blocks(ctx, "captures where the board was not found")
    assert missing["kind"] == "table" and missing["rows"] == [{"camera": "left", "captures without corners": "099.png"}]
    (per_camera,) = blocks(ctx, "per camera")
    assert {r["camera"]: r["no corners"] for r in per_camera["rows"]} == {"left": 1, "right": 0}
    detections = json.loads((tmp_path / "out" / "detections.json").read_text())
    assert detections["left"]["099.png"] == {"ids": [], "corners": []}  # kept, not dropped
    assert len(detections["left"]) == 9 and len(detections["right"]) == 8
    # the comparison succeeded: published beside OpenCV's
    assert ctx.metrics["mrcal_rms_px"] < 0.1 and "mrcal_focal_err_pct" in ctx.metrics
    (table,) = blocks(ctx, "OpenCV versus mrcal")
    assert table["kind"] == "table" and table["rows"][1]["backend"] == "mrcal.optimize"
    assert ctx.metrics["rms_px"] < 0.1 and ctx.metrics["focal_err_pct"] < 0.2


@pytest.fixture
def fake_mrcal(monkeypatch):
    """calibrate_mrcal replaced: its result is the OpenCV rig itself with the RMS `factor` times OpenCV's, or
    (factor None) a CalibrationError; the figures are left out (the other test draws them)."""
    import stages.calibrate.report as report

    state = {"factor": None, "joint": True}

    def fake(views, board, size, focal, lensmodel, seed):
        cal = seed
        if state["factor"] is None:
            raise CalibrationError("mrcal-calibrate-cameras failed (exit 1): no convergence")
        return MrcalResult(cal.rig.cameras, state["factor"] * cal.rig.rms, 1.0, 3, 100, "fake", joint=state["joint"],
                           method="fake")

    monkeypatch.setattr(mrcal_backend, "seed_from", lambda cal: cal)
    monkeypatch.setattr(mrcal_backend, "calibrate_mrcal", fake)
    for name in ("write_figures", "write_ground_truth_rays", "write_backend_difference"):
        monkeypatch.setattr(report, name, lambda *a, **k: None)
    return state


@pytest.mark.parametrize("factor, published", [(9.9, True), (10.1, False), (None, False)])
def test_a_failed_mrcal_comparison_is_reported_not_published(capture, tmp_path, fake_mrcal, factor, published):
    """An mrcal RMS above ten times OpenCV's, or an mrcal error, is a failed comparison: said in the report, no
    mrcal_* metrics; the OpenCV cameras are published either way."""
    fake_mrcal["factor"] = factor
    ctx = run_stage(capture, tmp_path / "out")
    failed = blocks(ctx, "OpenCV versus mrcal")
    assert len(failed) == 1
    assert {k for k in ctx.metrics if k.startswith("mrcal_")} == (
        {"mrcal_rms_px", "mrcal_outliers", "mrcal_focal_err_pct", "mrcal_rot_err_deg", "mrcal_trans_err_mm",
         "mrcal_ray_err_deg"} if published else set())
    if published:
        assert failed[0]["kind"] == "table" and ctx.metrics["mrcal_rms_px"] == pytest.approx(9.9 * ctx.metrics["rms_px"])
    else:
        assert failed[0]["kind"] == "text" and failed[0]["text"].startswith("The mrcal comparison failed on these captures")
        assert ("did not converge" if factor else "no convergence") in failed[0]["text"]
    assert {"rms_px", "focal_err_pct"} <= set(ctx.metrics)
    assert [c["id"] for c in json.loads((tmp_path / "out" / "cameras.json").read_text())["cameras"]] == ["left", "right"]


def test_mrcal_cameras_solved_one_by_one_have_no_pose_metrics(capture, tmp_path, fake_mrcal):
    fake_mrcal.update(factor=1.0, joint=False)
    ctx = run_stage(capture, tmp_path / "out")
    assert {k for k in ctx.metrics if k.startswith("mrcal_")} == {"mrcal_rms_px", "mrcal_outliers", "mrcal_focal_err_pct"}


def test_a_failed_mrcal_backend_is_an_error(capture, tmp_path, fake_mrcal):
    """With backend mrcal the comparison is the published result: its failure fails the stage."""
    from pipeline.errors import UserError

    fake_mrcal["factor"] = 10.1
    with pytest.raises(UserError, match="mrcal did not converge on these captures"):
        run_stage(capture, tmp_path / "out", backend="mrcal")


def test_a_lens_model_colmap_cannot_hold_skips_the_colmap_export_only(capture, tmp_path, fake_mrcal, caplog):
    """12 coefficients (their thin-prism terms solved, non-zero): the stage publishes cameras.json, cameras.yaml and
    the .cameramodel files, and says in its report and log why there is no colmap/, instead of failing."""
    with caplog.at_level(logging.WARNING):
        ctx = run_stage(capture, tmp_path / "out", coefficients=12, compare_mrcal=False)
    out = tmp_path / "out"
    assert not (out / "colmap").exists()
    assert {p.name for p in out.iterdir()} >= {"cameras.json", "cameras.yaml", "mrcal", "detections.json"}
    assert sorted(p.name for p in (out / "mrcal").iterdir()) == ["left.cameramodel", "right.cameramodel"]
    assert {c["model"] for c in json.loads((out / "cameras.json").read_text())["cameras"]} == {"opencv12"}
    (note,) = blocks(ctx, "exports")
    assert note["kind"] == "text" and note["text"].startswith("No colmap/ export (the other exports are written): "
                                                              "COLMAP's FULL_OPENCV has 8 coefficients")
    assert "camera left's opencv12 (s1 s2 s3 s4 non-zero), camera right's opencv12" in note["text"]
    assert any(r.levelname == "WARNING" and "COLMAP export skipped" in r.getMessage() for r in caplog.records)


# ---- `facestudio calibrate-images`: the same rules, its report.html ----


def run_command(capture: Path, out: Path, *options: str, blank: Path | None = None) -> dict:
    """calibrate-images (in this process, its own parser) on the capture's images, the left camera's image without
    the board at `blank` if given; returns the summary it prints."""
    import argparse
    import contextlib
    import io

    from stages.calibrate.cli import add_commands

    parser = argparse.ArgumentParser()
    commands = add_commands(parser.add_subparsers(dest="command"))
    lefts = sorted(str(p) for p in (capture / "calib" / "left").glob("*.png"))
    if blank is not None:
        shutil.copy(capture / "calib" / "left" / "099.png", blank)
        lefts = [p for p in lefts if not p.endswith("099.png")] + [str(blank)]
    rights = sorted(str(p) for p in (capture / "calib" / "right").glob("*.png"))
    args = parser.parse_args(["calibrate-images", "--board", RENDERED_BOARD, "--out", str(out), *options,
                              "--pair", *lefts, "--right", *rights])
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert commands["calibrate-images"](args) == 0
    return json.loads(stdout.getvalue())


@pytest.fixture
def quick_command(monkeypatch, fake_mrcal):
    """The command without its cross-validation (its figure is left out with the others): fake_mrcal's state."""
    import calibration.solve

    monkeypatch.setattr(calibration.solve, "cross_validate", lambda *a, **k: {})
    return fake_mrcal


def test_the_commands_report_lists_the_images_without_corners(capture, tmp_path, quick_command):
    """report.html names each image without corners by its path, escaped, as summary.json lists its capture."""
    import html

    blank = tmp_path / "left <099> & 'blank'.png"
    summary = run_command(capture, tmp_path / "out", "--coefficients", "4", blank=blank)
    assert summary["cameras"]["left"]["no_corners"] == ["099"] and summary["cameras"]["right"]["no_corners"] == []
    page = (tmp_path / "out" / "report.html").read_text()
    assert "<h2>images where the board was not found</h2>" in page
    assert f"<tr><td>left</td><td>{html.escape(str(blank))}</td></tr>" in page and str(blank) not in page
    listed = page.split("<h2>images where the board was not found</h2>")[1].split("</table>")[0]
    assert listed.count("<tr><td>") == 1  # the 16 images with the board are not listed


@pytest.mark.parametrize("factor, published", [(9.9, True), (10.1, False), (None, False)])
def test_the_commands_failed_mrcal_comparison_is_reported_not_published(capture, tmp_path, quick_command, capsys,
                                                                        factor, published):
    """The stage's rule in the command: under --compare-mrcal an mrcal error or an RMS above ten times OpenCV's is
    a failed comparison, said in summary.json, report.html and on stderr; OpenCV's cameras are exported either way."""
    quick_command["factor"] = factor
    summary = run_command(capture, tmp_path / "out", "--coefficients", "4", "--compare-mrcal")
    out = tmp_path / "out"
    assert json.loads((out / "summary.json").read_text()) == summary
    assert all((out / name).exists() for name in ("cameras.json", "cameras.yaml", "colmap", "left.cameramodel"))
    assert [c["id"] for c in json.loads((out / "cameras.json").read_text())["cameras"]] == ["left", "right"]
    page, stderr = (out / "report.html").read_text(), capsys.readouterr().err
    if published:
        assert summary["mrcal"]["rms_px"] == pytest.approx(9.9 * summary["stereo"]["rms_px"])
        assert "failed" not in summary["mrcal"] and "mrcal comparison failed" not in page + stderr
    else:
        reason = "mrcal did not converge on these captures" if factor else "mrcal-calibrate-cameras failed (exit 1)"
        assert set(summary["mrcal"]) == {"failed"} and summary["mrcal"]["failed"].startswith(reason)
        assert f"<p>The mrcal comparison failed on these captures: {reason}" in page
        assert f"warning: The mrcal comparison failed on these captures: {reason}" in stderr


def test_the_commands_failed_mrcal_backend_is_an_error(capture, tmp_path, quick_command):
    """With --backend mrcal the mrcal cameras are the result: no result, no exports."""
    from pipeline.errors import UserError

    quick_command["factor"] = 10.1
    with pytest.raises(UserError, match="mrcal did not converge on these captures"):
        run_command(capture, tmp_path / "out", "--coefficients", "4", "--backend", "mrcal")
    assert not (tmp_path / "out" / "cameras.json").exists()


def test_the_command_skips_only_the_colmap_export_of_a_lens_model_colmap_cannot_hold(capture, tmp_path, quick_command,
                                                                                    capsys):
    summary = run_command(capture, tmp_path / "out", "--coefficients", "12")
    out = tmp_path / "out"
    assert not (out / "colmap").exists()
    assert all((out / name).exists() for name in ("cameras.json", "cameras.yaml", "left.cameramodel", "right.cameramodel"))
    reason = summary["skipped_exports"]["colmap"]
    assert reason.startswith("COLMAP's FULL_OPENCV has 8 coefficients") and "camera left's opencv12" in reason
    assert f"No colmap/ export (the other exports are written): {reason}" in capsys.readouterr().err
    assert "<p>No colmap/ export (the other exports are written): COLMAP&#x27;s FULL_OPENCV" in (out / "report.html").read_text()


# ---- 12 (thin prism) and 14 (tilted sensor) coefficients ----

K = np.array([[800.0, 0, 321.0], [0, 802.0, 239.0], [0, 0, 1]])
PRISM = [-0.2, 0.08, 0.001, -0.0007, 0, 0, 0, 0, 0.02, 0.0, -0.015, 0.0]  # k1 k2 p1 p2 k3-k6, s1-s4
TILT = [*PRISM, 0.05, -0.04]  # tau_x, tau_y (radians)


def board_views(dist: list[float], noise_px: float = 0.02, n: int = 20) -> list[View]:
    """Corners of n tilted views of a 9x6 board through a camera K with `dist`, every one inside the image, with
    Gaussian noise."""
    board = parse_board("chessboard:9x6:25mm")
    obj = board.object_points()
    rng = np.random.default_rng(0)
    views = []
    while len(views) < n:
        rvec = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4)])
        centre = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.09, 0.09), rng.uniform(0.4, 0.7)])
        tvec = centre - cv2.Rodrigues(rvec)[0] @ np.array([*np.array(board.size) / 2, 0])
        px = cv2.projectPoints(obj, rvec, tvec, K, np.array(dist))[0].reshape(-1, 2)
        if (px > 5).all() and (px < [635, 475]).all():
            views.append(View(f"{len(views)}", Detection(np.arange(len(obj)), px + rng.normal(0, noise_px, px.shape))))
    return views


def test_twelve_coefficients_solve_the_thin_prism():
    """On a thin-prism lens the 8-coefficient model cannot reach the noise (0.048 px against 0.028 px); the 12 does
    (measured 0.0272 px) with s1, s3 within 0.0003 of the truth's 0.02, -0.015 and the principal point within 0.4 px."""
    board = parse_board("chessboard:9x6:25mm")
    views = board_views(PRISM)
    eight = calibrate_intrinsics("cam", (640, 480), views, board, coefficients=8, outlier_sigma=0)
    twelve = calibrate_intrinsics("cam", (640, 480), views, board, coefficients=12, outlier_sigma=0)
    assert twelve.camera.model == "opencv12" and len(twelve.camera.dist) == 12
    print("rms", eight.rms, twelve.rms, "s", twelve.camera.dist[8:], "K", twelve.camera.K)
    assert eight.rms > 0.04 and twelve.rms < 0.03
    np.testing.assert_allclose(twelve.camera.dist[8:], PRISM[8:], atol=0.002)
    np.testing.assert_allclose(twelve.camera.K, K, atol=1.5)


def test_fourteen_coefficients_solve_the_sensor_tilt():
    """On a tilted sensor the 14 coefficients recover the tilt (measured tau 0.056, -0.046 against 0.05, -0.04: the
    tilt trades with the principal point, 3.6 px off) and fit to the noise (0.0272 px; the 12: 0.0285 px)."""
    board = parse_board("chessboard:9x6:25mm")
    views = board_views(TILT)
    twelve = calibrate_intrinsics("cam", (640, 480), views, board, coefficients=12, outlier_sigma=0)
    fourteen = calibrate_intrinsics("cam", (640, 480), views, board, coefficients=14, outlier_sigma=0)
    assert fourteen.camera.model == "opencv14" and len(fourteen.camera.dist) == 14
    print("rms", twelve.rms, fourteen.rms, "tau", fourteen.camera.dist[12:], "K", fourteen.camera.K)
    assert fourteen.rms < 0.028 < twelve.rms
    np.testing.assert_allclose(fourteen.camera.dist[12:], TILT[12:], atol=0.015)


@pytest.mark.parametrize("dist", [PRISM, TILT], ids=["12", "14"])
def test_a_camera_of_twelve_or_fourteen_coefficients_projects_and_unprojects(dist):
    """Camera's projection, Jacobian and unprojection with the thin-prism and tilt terms (against OpenCV's
    projectPoints and finite differences), and the exports that hold them exactly."""
    from calibration.exports import mrcal_lensmodel

    cam = Camera("c", 640, 480, K, np.array(dist), R_from_axis_angle(np.array([0.1, -0.2, 0.05])), np.array([0.05, -0.02, 0.3]))
    rng = np.random.default_rng(1)
    pixels = rng.uniform([20, 20], [620, 460], (40, 2))
    cam_points = cam.unproject(pixels) * rng.uniform(0.5, 2, (40, 1))
    world = (cam_points - cam.t) @ cam.R
    np.testing.assert_allclose(cam.project(world), pixels, atol=1e-6)  # unproject inverts project
    ref = cv2.projectPoints(world, cam.rvec, cam.t, K, np.array(dist))[0].reshape(-1, 2)
    np.testing.assert_allclose(cam.project(world), ref, atol=1e-9)
    _, J = cam.project(world, jacobian=True)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-6
        np.testing.assert_allclose(J[:, :, k], (cam.project(world + d) - cam.project(world - d)) / 2e-6, atol=1e-2)
    assert mrcal_lensmodel(len(dist)) == "LENSMODEL_OPENCV12"  # mrcal's comparison solves the 12 for both


@pytest.mark.parametrize("count", [0, 4, 5, 8])
def test_the_lens_models_up_to_eight_coefficients_project_as_opencv_does(count):
    """Camera.project computes these in numpy from NUMPY_FROM_POINTS points on (projectPoints works out every
    parameter's Jacobian on every call): pixels and their Jacobian as OpenCV's projectPoints gives them, and a few
    points, which go to OpenCV, agree with the same points among many."""
    from calibration.camera import NUMPY_FROM_POINTS

    rng = np.random.default_rng(count)
    dist = rng.normal(0, [0.1, 0.05, 0.002, 0.002, 0.01, 0.05, 0.01, 0.005][:count])
    cam = Camera("c", 640, 480, K, dist, R_from_axis_angle(np.array([0.1, -0.2, 0.05])), np.array([0.05, -0.02, 0.3]))
    world = rng.normal(0, 0.1, (max(300, NUMPY_FROM_POINTS), 3))
    ref, J_ref = cv2.projectPoints(world, cam.rvec, cam.t, K, dist)
    px, J = cam.project(world, jacobian=True)
    np.testing.assert_allclose(px, ref.reshape(-1, 2), rtol=1e-12, atol=1e-8)
    np.testing.assert_allclose(cam.project(world), px, rtol=0, atol=0)
    # projectPoints' derivative with respect to its translation is the one with respect to the camera-frame point
    np.testing.assert_allclose(J, J_ref[:, 3:6].reshape(-1, 2, 3) @ cam.R, rtol=1e-7, atol=1e-6)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-7
        np.testing.assert_allclose(J[:, :, k], (cam.project(world + d) - cam.project(world - d)) / 2e-7,
                                   rtol=1e-5, atol=1e-3)
    few, J_few = cam.project(world[:10], jacobian=True)
    np.testing.assert_allclose(few, px[:10], rtol=1e-12, atol=1e-8)
    np.testing.assert_allclose(J_few, J[:10], rtol=1e-7, atol=1e-6)


@pytest.mark.parametrize("dist", [PRISM, TILT], ids=["12", "14"])
def test_exports_hold_twelve_and_fourteen_coefficients(tmp_path, dist):
    from calibration.exports import read_cameras_json, read_opencv_yaml, write_cameras_json, write_opencv_yaml

    cam = Camera("c", 640, 480, K, np.array(dist), R_from_axis_angle(np.array([0.1, -0.2, 0.05])), np.array([0.05, -0.02, 0.3]))
    write_cameras_json(tmp_path / "cameras.json", [cam])
    write_opencv_yaml(tmp_path / "cameras.yaml", [cam])
    for (back,) in (read_cameras_json(tmp_path / "cameras.json"), read_opencv_yaml(tmp_path / "cameras.yaml")):
        assert back.model == f"opencv{len(dist)}"
        np.testing.assert_array_equal(back.dist, cam.dist)


@pytest.mark.parametrize("dist", [PRISM, TILT], ids=["12", "14"])
def test_the_colmap_export_refuses_thin_prism_and_tilt_terms(tmp_path, dist):
    """COLMAP's FULL_OPENCV has 8 coefficients: a camera with thin-prism or tilt terms is refused by name (before
    anything is written) rather than exported without them; the same models with those terms zero export exactly."""
    from calibration.exports import read_colmap, write_colmap

    level = Camera("b", 640, 480, K, np.array(dist, float), R_from_axis_angle(np.array([0.1, -0.2, 0.05])),
                   np.array([0.05, -0.02, 0.3]))
    level.dist[8:] = 0
    cam = copy.deepcopy(level)
    cam.id, cam.dist = "c", np.array(dist, float)
    terms = "s1 s3" if len(dist) == 12 else "s1 s3 tau_x tau_y"
    reason = (f"colmap: COLMAP's FULL_OPENCV has 8 coefficients .*no thin-prism or tilt terms: it cannot hold camera "
              f"c's opencv{len(dist)} \\({terms} non-zero\\)$")  # camera b, with those terms zero, is not named
    with pytest.raises(CalibrationError, match=reason):
        write_colmap(tmp_path / "colmap", [level, cam])
    assert not (tmp_path / "colmap").exists()
    world = (level.unproject(np.array([[20.0, 20.0], [600.0, 400.0], [320.0, 240.0]])) - level.t) @ level.R
    write_colmap(tmp_path / "colmap", [level])
    (back,) = read_colmap(tmp_path / "colmap")
    np.testing.assert_allclose(back.project(world), level.project(world), atol=1e-9)


# ---- the legacy ChArUco layout ----


def test_the_legacy_charuco_layout():
    """`:legacy` selects OpenCV's layout before 4.6, which differs from the current one on boards with an even
    number of rows: each layout is found only by its own spec, every corner where the camera projects it."""
    legacy = parse_board("charuco:6x6:40mm:30mm:DICT_4X4_50:legacy")
    current = parse_board("charuco:6x6:40mm:30mm:DICT_4X4_50")
    assert legacy.legacy and not current.legacy and legacy.charuco().getLegacyPattern()
    assert not current.charuco().getLegacyPattern()
    assert parse_board(legacy.text) == legacy and legacy.text.endswith(":legacy")
    np.testing.assert_array_equal(legacy.object_points(), current.object_points())  # same corners, other squares
    with pytest.raises(CalibrationError, match="unknown option 'mirrored' \\(only 'legacy'\\)"):
        parse_board("charuco:6x6:40mm:30mm:DICT_4X4_50:mirrored")

    from test_calibrate import MARGIN, PX_PER_M

    cam = Camera("c", 640, 480, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(4))
    R = R_from_axis_angle(np.array([0.3, -0.2, 0.05]))
    T = T_from_R_t(R, np.array([0, 0, 0.6]) - R @ np.array([*np.array(legacy.size) / 2, 0]))
    rays = pixel_rays(cam, 2)
    for printed in (legacy, current):
        img = render_board(printed.image(PX_PER_M, MARGIN).astype(np.float32), rays, T, (640, 480))
        other = current if printed is legacy else legacy
        assert len(detect(other, img)) == 0, printed.text
        det = detect(printed, img)
        assert sorted(det.ids.tolist()) == list(range(25)), printed.text
        truth = cam.project(printed.object_points()[det.ids] @ R.T + T[:3, 3])
        assert np.linalg.norm(det.corners - truth, axis=1).max() < 0.5  # measured 0.22 / 0.24 px
