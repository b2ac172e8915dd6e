"""calibrate: intrinsics of every camera and the rig's extrinsics from the synchronised board captures.

Backends (param `backend`): `opencv` (calibrateCamera per camera, then a joint least-squares over all
cameras and board poses, see calibration/rig.py) and `mrcal` (mrcal.optimize on the same detections,
seeded with the OpenCV solution; the mrcal-calibrate-cameras tool where the module is missing).
Artifact: cameras.json (the project's schema), cameras.yaml (OpenCV), colmap/ (a COLMAP text model, where
FULL_OPENCV holds the lens model), mrcal/<camera>.cameramodel (where mrcal has the lens model), detections.json.
"""

from __future__ import annotations

import json

import numpy as np

from calibration.errors import CalibrationError
from pipeline.context import StageContext
from pipeline.errors import UserError


def run(ctx: StageContext) -> None:
    try:
        _calibrate(ctx)
    except CalibrationError as exc:
        raise UserError(str(exc)) from None


def _calibrate(ctx: StageContext) -> None:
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
    from calibration.rig import ground_truth_errors
    from calibration.solve import CameraImages, calibrate, cross_validate, detect_all
    from stages.capture.session import Session
    from stages.ground_truth import ground_truth

    from .params import CalibrateParams
    from .report import write_backend_difference, write_figures, write_ground_truth_rays

    p = CalibrateParams.model_validate(ctx.params)
    capture = ctx.inputs["capture"]
    session = Session.load(capture.file(Session.FILE))
    board = parse_board(session.board)
    images = [CameraImages(c, {name: capture.file(f"calib/{c}/{name}") for name in session.board_captures.get(c, ())})
              for c in session.cameras]
    for cam in images:
        if not cam.images:
            raise CalibrationError(f"camera {cam.id}: no board captures in calib/{cam.id}/: record the board with "
                                   "every camera")
    progress = ctx.progress.start(sum(len(c.images) for c in images), "detect")
    views, sizes, failed = detect_all(images, board, progress.advance)
    (ctx.out_dir / "detections.json").write_text(json.dumps({
        c: {v.name: {"ids": v.detection.ids.tolist(), "corners": np.round(v.detection.corners, 4).tolist()} for v in vs}
        for c, vs in views.items()}))
    cal = calibrate(views, sizes, board, p.coefficients, p.outlier_sigma, joint=True,
                    refine_intrinsics=p.refine_intrinsics, min_views=p.min_views)
    cameras = cal.cameras
    metrics = {"cameras": len(cameras), "rms_px": cal.rig.rms if cal.rig else cal.intrinsics[cameras[0].id].rms,
               "worst_px": max(float(np.linalg.norm(r, axis=1).max()) for r in cal.rig.residuals.values()) if cal.rig
               else cal.intrinsics[cameras[0].id].worst}
    mrcal = None
    if p.backend == "mrcal" or p.compare_mrcal:
        from calibration.mrcal_backend import calibrate_mrcal, check_mrcal_comparison, seed_from

        focal = float(np.median([r.camera.K[0, 0] for r in cal.intrinsics.values()]))
        try:
            mrcal = calibrate_mrcal(views, board, sizes[cameras[0].id], focal, mrcal_lensmodel(p.coefficients), seed_from(cal))
            check_mrcal_comparison(mrcal.rms, metrics["rms_px"])
        except CalibrationError as exc:
            if p.backend == "mrcal":
                raise
            mrcal = None
            ctx.log.warning("mrcal comparison failed: %s", exc)
            ctx.report.text(f"The mrcal comparison failed on these captures: {exc}", title="OpenCV versus mrcal")
    if mrcal is not None:
        metrics.update({"mrcal_rms_px": mrcal.rms, "mrcal_outliers": mrcal.outliers})
        if p.backend == "mrcal":
            for m in mrcal.cameras:
                m.rms_px = mrcal.rms
            cameras = mrcal.cameras
            metrics.update({"rms_px": mrcal.rms, "worst_px": mrcal.worst})
    gt = ground_truth(capture.path)
    table = []
    if gt is not None:
        truth = gt.cameras
        metrics.update(ground_truth_errors(cameras, truth))
        if mrcal is not None and p.backend != "mrcal":
            theirs = ground_truth_errors(mrcal.cameras, truth)
            metrics["mrcal_focal_err_pct"] = theirs["focal_err_pct"]
            if mrcal.joint:
                metrics.update({f"mrcal_{k}": theirs[k] for k in ("rot_err_deg", "trans_err_mm", "ray_err_deg")})
    for c in cameras:
        res = cal.intrinsics[c.id]
        row = {"camera": c.id, "fx": c.K[0, 0], "fy": c.K[1, 1], "cx": c.K[0, 2], "cy": c.K[1, 2],
               "rms px": c.rms_px, "intrinsics-only rms px": res.rms, "worst px": res.worst,
               "views used": len(res.views), "views rejected": len(res.rejected_views),
               "points rejected": res.rejected_points, "no corners": len(failed[c.id])}
        if gt is not None:
            row["focal err %"] = abs(c.K[0, 0] / gt.cameras[c.id].K[0, 0] - 1) * 100
        table.append(row)
    crossval = cross_validate(views, sizes, board, p.coefficients, p.outlier_sigma) if p.cross_validate else {}
    if crossval:
        metrics["crossval_diff_px"] = float(np.median([np.percentile(d, 90) for d in crossval.values()]))
    ctx.metrics.update(metrics)
    write_cameras_json(ctx.out_dir / "cameras.json", cameras, {"backend": p.backend, "board": board.text})
    write_opencv_yaml(ctx.out_dir / "cameras.yaml", cameras)
    no_colmap = colmap_refusal(cameras)  # thin-prism or tilt terms, which FULL_OPENCV has not: the other exports stand
    if no_colmap is None:
        write_colmap(ctx.out_dir / "colmap", cameras)
    else:
        ctx.log.warning("COLMAP export skipped: %s", no_colmap)
    (ctx.out_dir / "mrcal").mkdir()
    for c in cameras:
        if cameramodel_lensmodel(c.dist) is not None:
            write_cameramodel(ctx.out_dir / "mrcal" / f"{c.id}.cameramodel", c)
    ctx.report.table(table, title="per camera")
    if any(cameramodel_lensmodel(c.dist) is None for c in cameras):
        ctx.report.text("No mrcal/*.cameramodel of the cameras whose sensor tilt (OpenCV's 14 coefficients) is not "
                        "zero: mrcal has no tilted-sensor lens model.", title="exports")
    if no_colmap is not None:
        ctx.report.text(f"No colmap/ export (the other exports are written): {no_colmap}", title="exports")
    if mrcal is not None:
        ctx.report.table([{"backend": "opencv + joint rig", "rms px": metrics["rms_px"] if p.backend != "mrcal" else cal.rig.rms,
                           **{k: metrics.get(k) for k in ("focal_err_pct", "rot_err_deg", "trans_err_mm", "ray_err_deg")}},
                          {"backend": mrcal.method, "rms px": mrcal.rms, "outliers": mrcal.outliers,
                           **{k: metrics.get(f"mrcal_{k}")
                              for k in ("focal_err_pct", "rot_err_deg", "trans_err_mm", "ray_err_deg")}}],
                         title="OpenCV versus mrcal")
    if any(failed.values()):
        ctx.report.table([{"camera": c, "captures without corners": ", ".join(v)} for c, v in failed.items() if v],
                         title="captures where the board was not found")
    write_figures(ctx.report, cal, crossval)
    if gt is not None:
        write_ground_truth_rays(ctx.report, cal, cameras, gt.cameras)
    if mrcal is not None:
        write_backend_difference(ctx.report, cal.cameras, mrcal.cameras)
