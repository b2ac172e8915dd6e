"""`facestudio calibrate-images`: one camera (or a stereo pair) from a folder of board photos."""

from __future__ import annotations

import argparse
import html
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from calibration.errors import CalibrationError
from pipeline.errors import UserError

from .params import CalibrateParams, choices


def _capture_names(paths: list[Path]) -> dict[str, Path]:
    """Capture names from file names: the digits in them (left03.jpg and right03.jpg are capture 03)."""
    import re

    out = {}
    for p in paths:
        digits = "".join(re.findall(r"\d+", p.stem)) or p.stem
        if digits in out:
            raise UserError(f"{p}: same capture number as {out[digits]}")
        out[digits] = p
    return out


def _params(args: argparse.Namespace) -> CalibrateParams:
    """The command's options through the calibrate stage's model: the same choices, bounds and defaults."""
    try:
        return CalibrateParams(backend=args.backend, coefficients=args.coefficients, outlier_sigma=args.outlier_sigma,
                               min_views=args.min_views, compare_mrcal=args.compare_mrcal, refine_intrinsics=False,
                               cross_validate=True)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise UserError(f"--{str(err['loc'][0]).replace('_', '-')}: {err['msg']}") from None


def calibrate_images(args: argparse.Namespace) -> int:
    try:
        return _calibrate_images(args)
    except CalibrationError as exc:
        raise UserError(str(exc)) from None


def _calibrate_images(args: argparse.Namespace) -> int:
    from calibration.boards import parse_board
    from calibration.exports import (
        cameramodel_lensmodel,
        colmap_refusal,
        mrcal_lensmodel,
        write_cameramodel,
        write_cameras_json,
        write_colmap,
        write_opencv_yaml,
    )
    from calibration.solve import CameraImages, calibrate, cross_validate, detect_all
    from pipeline.context import Report

    from .report import write_backend_difference, write_figures

    params = _params(args)
    board = parse_board(args.board)
    if args.pair:
        if not args.right:
            raise UserError("--pair needs --right RIGHT... as well")
        cams = [CameraImages("left", _capture_names([Path(p) for p in args.pair])),
                CameraImages("right", _capture_names([Path(p) for p in args.right]))]
    else:
        if not args.images:
            raise UserError("no images given")
        cams = [CameraImages("camera", _capture_names([Path(p) for p in args.images]))]
    for cam in cams:
        for path in cam.images.values():
            if not path.is_file():
                raise UserError(f"{path}: no such image")
    views, sizes, failed = detect_all(cams, board)
    cal = calibrate(views, sizes, board, params.coefficients, params.outlier_sigma, joint=len(cams) > 1,
                    refine_intrinsics=False, min_views=params.min_views)
    cameras = cal.cameras
    summary = {"board": board.text, "coefficients": params.coefficients,
               "cameras": {c.id: {"fx": c.K[0, 0], "fy": c.K[1, 1], "cx": c.K[0, 2], "cy": c.K[1, 2],
                                  "dist": c.dist.tolist(), "rms_px": cal.intrinsics[c.id].rms,
                                  "worst_px": cal.intrinsics[c.id].worst, "views": len(cal.intrinsics[c.id].views),
                                  "no_corners": failed[c.id]} for c in cameras}}
    if cal.rig is not None:
        summary["stereo"] = {"rms_px": cal.rig.rms, "t_right_from_left": cameras[1].t.tolist(),
                             "baseline": float(np.linalg.norm(cameras[1].t)),
                             "rotation_deg": float(np.degrees(np.linalg.norm(cameras[1].rvec)))}
    mrcal_cameras, notes = None, []  # notes: what the report and stderr say beside the results
    if params.backend == "mrcal" or params.compare_mrcal:
        from calibration.mrcal_backend import calibrate_mrcal, check_mrcal_comparison, seed_from

        opencv_rms = cal.rig.rms if cal.rig is not None else cal.intrinsics[cameras[0].id].rms  # the stage's reference
        try:
            m = calibrate_mrcal(views, board, sizes[cameras[0].id], float(cameras[0].K[0, 0]),
                                mrcal_lensmodel(params.coefficients), seed_from(cal))
            check_mrcal_comparison(m.rms, opencv_rms)
        except CalibrationError as exc:
            if params.backend == "mrcal":  # mrcal's cameras are the result: no result, no exports
                raise
            # a comparison only: OpenCV's cameras are still published, the failure said instead of mrcal's numbers
            summary["mrcal"] = {"failed": str(exc)}
            notes.append(f"The mrcal comparison failed on these captures: {exc}")
        else:
            summary["mrcal"] = {"method": m.method, "rms_px": m.rms, "worst_px": m.worst, "outliers": m.outliers,
                                "points": m.points, "fx": [c.K[0, 0] for c in m.cameras]}
            if params.backend == "mrcal":
                cameras = m.cameras
            mrcal_cameras = m.cameras
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_cameras_json(out / "cameras.json", cameras, {"board": board.text})
    write_opencv_yaml(out / "cameras.yaml", cameras)
    no_colmap = colmap_refusal(cameras)  # thin-prism or tilt terms, which FULL_OPENCV has not: the other exports stand
    if no_colmap is None:
        write_colmap(out / "colmap", cameras)
    else:
        summary["skipped_exports"] = {"colmap": no_colmap}
        notes.append(f"No colmap/ export (the other exports are written): {no_colmap}")
    for c in cameras:
        if cameramodel_lensmodel(c.dist) is not None:  # mrcal has no tilted-sensor model
            write_cameramodel(out / f"{c.id}.cameramodel", c)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    report = Report(out)
    write_figures(report, cal, cross_validate(views, sizes, board, params.coefficients, params.outlier_sigma))
    if mrcal_cameras is not None:
        write_backend_difference(report, cal.cameras, mrcal_cameras)
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v['fx']:.3f}</td><td>{v['cx']:.3f}</td><td>{v['cy']:.3f}</td>"
                   f"<td>{v['rms_px']:.4f}</td><td>{v['views']}</td></tr>" for k, v in summary["cameras"].items())
    # the images without corners, by the paths given (listed, not dropped silently: docs/stages/calibrate.md)
    missing = "".join(f"<tr><td>{html.escape(cam.id)}</td><td>{html.escape(str(cam.images[name]))}</td></tr>"
                      for cam in cams for name in failed[cam.id])
    missing = (f"<h2>images where the board was not found</h2><table border=1><tr><th>camera</th><th>image</th></tr>"
               f"{missing}</table>" if missing else "<p>The board was found in every image.</p>")
    said = "".join(f"<p>{html.escape(note)}</p>" for note in notes)
    figures = "".join(f'<figure><img src="report/{b["file"]}"><figcaption>{html.escape(b["caption"])}</figcaption></figure>'
                      for b in report.blocks if b["kind"] == "image")
    (out / "report.html").write_text(f"<!doctype html><meta charset='utf-8'><title>calibration</title>"
                                     f"<h1>calibration of {len(cameras)} camera(s), {html.escape(board.text)}</h1>"
                                     f"<table border=1><tr><th>camera</th><th>fx</th><th>cx</th><th>cy</th><th>rms px</th>"
                                     f"<th>views</th></tr>{rows}</table>{missing}{said}{figures}")
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)
    print(json.dumps(summary, indent=1))
    return 0


def add_commands(sub: argparse._SubParsersAction) -> dict[str, Callable[[argparse.Namespace], int]]:
    p = sub.add_parser("calibrate-images", help="calibrate one camera (or a stereo pair) from board photos")
    p.add_argument("--board", required=True, help="e.g. chessboard:9x6:25mm or charuco:5x7:40mm:30mm:DICT_6X6_250")
    p.add_argument("--out", required=True)
    fields = CalibrateParams.model_fields
    p.add_argument("--coefficients", type=int, choices=choices("coefficients"), default=fields["coefficients"].default,
                   help=fields["coefficients"].description)
    p.add_argument("--outlier-sigma", type=float, default=fields["outlier_sigma"].default,
                   help=fields["outlier_sigma"].description)
    p.add_argument("--min-views", type=int, default=fields["min_views"].default, help=fields["min_views"].description)
    p.add_argument("--backend", choices=choices("backend"), default=fields["backend"].default,
                   help=fields["backend"].description)
    p.add_argument("--compare-mrcal", action="store_true", help=fields["compare_mrcal"].description)
    p.add_argument("--pair", nargs="+", metavar="LEFT", help="left images of a stereo pair (with --right)")
    p.add_argument("--right", nargs="+", metavar="RIGHT")
    p.add_argument("images", nargs="*", metavar="IMAGE")
    return {"calibrate-images": calibrate_images}
