"""The mrcal backend: detections written in mrcal's corners format, solved by the Debian `mrcal`
package's `mrcal-calibrate-cameras` (all cameras jointly), models read back from its .cameramodel files.

mrcal wants a full grid per image: each image lists every corner of the W x H grid in row-major
order; a corner that was not detected carries decimation level `-`, which mrcal ignores.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import UserError

from .boards import BoardSpec
from .camera import Camera
from .exports import read_cameramodel
from .intrinsics import View

TOOL = "mrcal-calibrate-cameras"


@dataclass
class MrcalResult:
    cameras: list[Camera]
    rms: float
    worst: float
    outliers: int
    points: int
    log: str
    joint: bool = True  # False: one solve per camera, no extrinsics


def grid_size(board: BoardSpec) -> tuple[int, int]:
    """Inner-corner grid (width, height); ChArUco corner ids run row-major over it."""
    return (board.cols, board.rows) if board.kind == "chessboard" else (board.cols - 1, board.rows - 1)


def write_corners(path: Path, views: dict[str, list[View]], board: BoardSpec) -> list[str]:
    """corners.vnl; returns one filename glob per camera, in the order of `views`."""
    w, h = grid_size(board)
    captures = sorted({v.name for vs in views.values() for v in vs})
    frame = {name: i for i, name in enumerate(captures)}
    lines, globs = ["# filename x y level"], []
    for ci, (cam, vs) in enumerate(views.items()):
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


def calibrate_mrcal(views: dict[str, list[View]], board: BoardSpec, size: tuple[int, int], focal_guess: float,
                    lensmodel: str = "LENSMODEL_OPENCV8") -> MrcalResult:
    """All cameras in one solve (intrinsics and extrinsics); above the tool's limit of 10 cameras, one
    solve per camera (intrinsics only: the returned cameras then carry no extrinsics)."""
    if len(views) > MAX_CAMERAS:
        parts = [_solve({c: vs}, board, size, focal_guess, lensmodel) for c, vs in views.items()]
        points = sum(p.points for p in parts)
        rms = float(sum(p.rms**2 * p.points for p in parts) / max(points, 1)) ** 0.5
        return MrcalResult([p.cameras[0] for p in parts], rms, max(p.worst for p in parts),
                           sum(p.outliers for p in parts), points, "\n".join(p.log for p in parts), joint=False)
    return _solve(views, board, size, focal_guess, lensmodel)


def _solve(views: dict[str, list[View]], board: BoardSpec, size: tuple[int, int], focal_guess: float,
           lensmodel: str) -> MrcalResult:
    if shutil.which(TOOL) is None:
        raise UserError(f"{TOOL} not found: install the Debian package mrcal (`make setup` does so as root)")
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
            raise UserError(f"{TOOL} failed (exit {proc.returncode}): {log.strip().splitlines()[-1] if log.strip() else ''}")
        models = sorted(Path(tmp).glob("*.cameramodel"))
        cameras = [read_cameramodel(m, cam) for m, cam in zip(models, views)]
    rms = float(re.findall(r"## RMS error: ([\d.eE+-]+)", log)[-1])
    worst_match = re.search(r"Worst (?:residual \(by measurement\)|reprojection error): ([\d.]+)", log)
    worst = float(worst_match.group(1)) if worst_match else float("nan")
    m = re.search(r"Noutliers: (\d+) out of (\d+)", log)
    return MrcalResult(cameras, rms, worst, int(m.group(1)) if m else 0, int(m.group(2)) if m else 0, log)
