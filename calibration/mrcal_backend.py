"""The mrcal backend, two ways to one solve of every camera and board pose:

- mrcal's Python module (Debian's python3-mrcal, importable by the system interpreter only: it is built
  against the system numpy), seeded with the OpenCV solution: calibration/mrcal_solve.py runs
  mrcal.optimize there on the same detections. Any number of cameras; converges from the seed where the
  tool's own initialisation does not (boards that overfill every view).
- the `mrcal-calibrate-cameras` tool, where the module is not importable or there is no seed: detections
  written in its corners format, models read back from its .cameramodel files. mrcal wants a full grid
  per image: each image lists every corner of the W x H grid in row-major order; a corner that was not
  detected carries decimation level `-`, which mrcal ignores.
"""

from __future__ import annotations

import functools
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .boards import BoardSpec
from .camera import Camera
from .errors import CalibrationError
from .exports import read_cameramodel
from .intrinsics import View
from .poses import T_from_rt6, T_from_rvec_tvec, rt6_from_T
from .solve import Calibration

TOOL = "mrcal-calibrate-cameras"
SYSTEM_PYTHON = "/usr/bin/python3"
SOLVER = Path(__file__).with_name("mrcal_solve.py")


@dataclass
class MrcalResult:
    cameras: list[Camera]
    rms: float  # over the inlier corners, of |observed - projected| as OpenCV's RMS (mrcal prints it per coordinate: / sqrt 2)
    worst: float
    outliers: int
    points: int
    log: str
    joint: bool = True  # False: one solve per camera, no extrinsics
    method: str = TOOL


def grid_size(board: BoardSpec) -> tuple[int, int]:
    """Inner-corner grid (width, height); ChArUco corner ids run row-major over it."""
    return (board.cols, board.rows) if board.kind == "chessboard" else (board.cols - 1, board.rows - 1)


def write_corners(path: Path, views: dict[str, list[View]], board: BoardSpec) -> list[str]:
    """corners.vnl; returns one filename glob per camera, in the order of `views`."""
    w, h = grid_size(board)
    captures = sorted({v.name for vs in views.values() for v in vs})
    frame = {name: i for i, name in enumerate(captures)}
    lines, globs = ["# filename x y level"], []
    for ci, vs in enumerate(views.values()):
        globs.append(f"cam{ci:03d}-*.png")
        for v in vs:
            fname = f"cam{ci:03d}-{frame[v.name]:05d}.png"
            if len(v.detection) == 0:
                lines.append(f"{fname} - - -")
                continue
            found = dict(zip(v.detection.ids.tolist(), v.detection.corners.tolist()))
            for k in range(w * h):
                lines.append(f"{fname} {found[k][0]:.4f} {found[k][1]:.4f} 0" if k in found else f"{fname} 0 0 -")
    path.write_text("\n".join(lines) + "\n")
    return globs


MAX_CAMERAS = 10  # mrcal-calibrate-cameras refuses more globs than this


@functools.cache
def module_available() -> bool:
    """Whether the system interpreter imports mrcal (python3-mrcal)."""
    if not Path(SYSTEM_PYTHON).exists():
        return False
    return subprocess.run([SYSTEM_PYTHON, "-c", "import mrcal"], capture_output=True, check=False).returncode == 0


Seed = tuple[list[Camera], dict[str, np.ndarray]]  # cameras in one world frame, capture -> 4x4 T_world_board


def seed_from(cal: Calibration) -> Seed:
    """OpenCV's solution as mrcal's seed: the joint rig's cameras and board poses, or for one camera its
    intrinsic solve's board poses, the camera at the world origin."""
    if cal.rig is not None:
        return cal.rig.cameras, cal.rig.T_world_board
    (res,) = cal.intrinsics.values()
    T_world_board = dict(zip(res.views, T_from_rvec_tvec(np.array(res.rvecs), np.array(res.tvecs))))
    c = res.camera
    return [Camera(c.id, c.width, c.height, c.K, c.dist, np.eye(3), np.zeros(3))], T_world_board


def calibrate_mrcal(views: dict[str, list[View]], board: BoardSpec, size: tuple[int, int], focal_guess: float,
                    lensmodel: str = "LENSMODEL_OPENCV8", seed: Seed | None = None) -> MrcalResult:
    """All cameras in one solve (intrinsics and extrinsics). With a seed and mrcal's module:
    mrcal.optimize from that seed, the cameras returned in the seed's world frame. Otherwise the tool, and
    above its limit of 10 cameras one solve per camera (intrinsics only: no extrinsics then)."""
    if seed is not None and module_available():
        return _solve_seeded(views, board, lensmodel, *seed)
    if len(views) > MAX_CAMERAS:
        parts = [_solve({c: vs}, board, size, focal_guess, lensmodel) for c, vs in views.items()]
        points = sum(p.points for p in parts)
        rms = float(sum(p.rms**2 * p.points for p in parts) / max(points, 1)) ** 0.5
        return MrcalResult([p.cameras[0] for p in parts], rms, max(p.worst for p in parts),
                           sum(p.outliers for p in parts), points, "\n".join(p.log for p in parts), joint=False)
    return _solve(views, board, size, focal_guess, lensmodel)


def _solve_seeded(views: dict[str, list[View]], board: BoardSpec, lensmodel: str, seed: list[Camera],
                  T_world_board: dict[str, np.ndarray]) -> MrcalResult:
    w, h = grid_size(board)
    # mrcal's board frame has corner (row i, column j) at (j, i, 0) * spacing; ours is offset to corner 0
    T_board_mrcalboard = T_from_rvec_tvec(np.zeros(3), board.object_points()[0])
    n_dist = int(lensmodel.rsplit("OPENCV", 1)[1])
    T_ref_world = seed[0].T_cam_world  # mrcal's reference frame is its first camera
    intrinsics = np.array([[*c.K[[0, 1, 0, 1], [0, 1, 2, 2]], *np.pad(c.dist, (0, n_dist))[:n_dist]] for c in seed])
    extrinsics = rt6_from_T(np.array([c.T_cam_world @ np.linalg.inv(T_ref_world) for c in seed[1:]]).reshape(-1, 4, 4))
    seen = [(ci, v) for ci, c in enumerate(seed) for v in views[c.id] if v.name in T_world_board and len(v.detection)]
    captures = sorted({v.name for _, v in seen})
    frame_of = {n: i for i, n in enumerate(captures)}
    frames = rt6_from_T(np.array([T_ref_world @ T_world_board[n] @ T_board_mrcalboard for n in captures]))
    seen.sort(key=lambda o: (frame_of[o[1].name], o[0]))  # mrcal wants the observations ordered by frame
    observations = np.zeros((len(seen), h * w, 3))
    observations[..., 2] = -1.0  # not detected: mrcal skips weights < 0
    for k, (_, v) in enumerate(seen):
        observations[k, v.detection.ids, :2] = v.detection.corners
        observations[k, v.detection.ids, 2] = 1.0
    indices = np.array([(frame_of[v.name], ci, ci - 1) for ci, v in seen], np.int32)
    with tempfile.TemporaryDirectory(prefix="fs-mrcal-") as tmp:
        problem, solution = Path(tmp) / "problem.npz", Path(tmp) / "solution.npz"
        np.savez(problem, intrinsics=intrinsics, extrinsics_rt_fromref=extrinsics, frames_rt_toref=frames,
                 observations_board=observations.reshape(-1, h, w, 3), indices_frame_camintrinsics_camextrinsics=indices,
                 imagersizes=np.array([(c.width, c.height) for c in seed]), lensmodel=lensmodel, spacing=board.square)
        proc = subprocess.run([SYSTEM_PYTHON, str(SOLVER), str(problem), str(solution)], capture_output=True, text=True,
                              check=False)
        if proc.returncode != 0:
            last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"
            raise CalibrationError(f"mrcal.optimize failed: {last}")
        with np.load(solution) as f:
            out = dict(f)
    cameras = []
    for ci, cam in enumerate(seed):
        fx, fy, cx, cy, *dist = out["intrinsics"][ci]
        rt6_cam_ref = out["extrinsics_rt_fromref"][ci - 1] if ci else np.zeros(6)
        T = T_from_rt6(rt6_cam_ref) @ T_ref_world  # back into the seed's world frame
        cameras.append(Camera(cam.id, cam.width, cam.height, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]),
                              np.array(dist), T[:3, :3], T[:3, 3]))
    inliers = out["weights"] > 0
    worst = float(np.linalg.norm(out["residuals"], axis=-1)[inliers].max())
    log = (f"mrcal.optimize ({lensmodel}, seeded from OpenCV): {len(seen)} board observations of {len(captures)} "
           f"captures, RMS {float(out['rms']):.4f} px, {int(out['outliers'])} outliers, "
           f"board warp {out['calobject_warp'].round(6).tolist()} m")
    return MrcalResult(cameras, float(out["rms"]), worst, int(out["outliers"]), int((observations[..., 2] > 0).sum()), log,
                       joint=True, method="mrcal.optimize")


def _solve(views: dict[str, list[View]], board: BoardSpec, size: tuple[int, int], focal_guess: float,
           lensmodel: str) -> MrcalResult:
    if shutil.which(TOOL) is None:
        raise CalibrationError(f"{TOOL} not found: install the Debian package mrcal (`make setup` does so as root)")
    w, h = grid_size(board)
    with tempfile.TemporaryDirectory(prefix="fs-mrcal-") as tmp:
        corners = Path(tmp) / "corners.vnl"
        globs = write_corners(corners, views, board)
        cmd = [TOOL, "--corners-cache", str(corners), "--lensmodel", lensmodel, "--focal", f"{focal_guess:.1f}",
               "--object-spacing", f"{board.square:.9g}", "--object-width-n", str(w), "--object-height-n", str(h),
               "--imagersize", str(size[0]), str(size[1]), "--outdir", tmp, *globs]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        log = proc.stdout + proc.stderr
        if proc.returncode != 0:
            raise CalibrationError(f"{TOOL} failed (exit {proc.returncode}): "
                                   f"{log.strip().splitlines()[-1] if log.strip() else ''}")
        models = sorted(Path(tmp).glob("*.cameramodel"))
        cameras = [read_cameramodel(m, cam) for m, cam in zip(models, views)]
    rms = float(re.findall(r"## RMS error: ([\d.eE+-]+)", log)[-1]) * 2**0.5
    worst_match = re.search(r"Worst (?:residual \(by measurement\)|reprojection error): ([\d.]+)", log)
    worst = float(worst_match.group(1)) if worst_match else float("nan")
    m = re.search(r"Noutliers: (\d+) out of (\d+)", log)
    return MrcalResult(cameras, rms, worst, int(m.group(1)) if m else 0, int(m.group(2)) if m else 0, log)


def check_mrcal_comparison(mrcal_rms: float, opencv_rms: float) -> None:
    """The failed-comparison rule of docs/stages/calibrate.md: an mrcal RMS above ten times OpenCV's is a solve
    that did not converge, not a result (a CalibrationError, like an mrcal error)."""
    if mrcal_rms > 10 * opencv_rms:
        raise CalibrationError(f"mrcal did not converge on these captures (RMS {mrcal_rms:.3g} px against "
                               f"OpenCV's {opencv_rms:.3g} px)")
