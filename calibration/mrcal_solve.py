"""A seeded mrcal solve, run by the interpreter that has mrcal's Python module (Debian's python3-mrcal,
built for the system Python and its numpy, not for the project's environment):

    /usr/bin/python3 calibration/mrcal_solve.py PROBLEM.npz SOLUTION.npz

PROBLEM holds mrcal.optimize's inputs in its own conventions (intrinsics, extrinsics_rt_fromref,
frames_rt_toref, observations_board, indices_frame_camintrinsics_camextrinsics, imagersizes, lensmodel,
spacing); SOLUTION the optimised intrinsics, extrinsics and frames, the observations' weights after
outlier rejection (< 0: rejected), the board-corner residuals and the RMS. Only numpy and mrcal are
imported here: this file is not part of the project's package at run time.
"""

import sys

import numpy as np


def solve(problem: dict) -> dict:
    import mrcal

    intrinsics = np.array(problem["intrinsics"], float)
    extrinsics = np.array(problem["extrinsics_rt_fromref"], float).reshape(-1, 6)
    frames = np.array(problem["frames_rt_toref"], float)
    observations = np.array(problem["observations_board"], float)
    indices = np.array(problem["indices_frame_camintrinsics_camextrinsics"], np.int32)
    missing = observations[..., 2] < 0
    calobject_warp = np.zeros(2)
    # Outlier rejection straight from the seed made the result depend on floating-point rounding (fx 524 to 534
    # on OpenCV's sample, FMA or not): as mrcal-calibrate-cameras does, the frames and the intrinsics' core settle
    # first, then everything is solved with rejection from there
    for distortions, reject in ((False, False), (True, True)):
        stats = mrcal.optimize(intrinsics, extrinsics, frames, None, observations, indices, None, None,
                               str(problem["lensmodel"]), imagersizes=np.array(problem["imagersizes"], np.int32),
                               calobject_warp=calobject_warp, do_optimize_calobject_warp=distortions,
                               do_optimize_intrinsics_distortions=distortions,
                               calibration_object_spacing=float(problem["spacing"]),
                               do_apply_outlier_rejection=reject, do_apply_regularization=True)
    n_board = observations[..., 0].size * 2
    residuals = np.asarray(stats["x"])[:n_board].reshape(*observations.shape[:3], 2)
    inliers = observations[..., 2] > 0
    # mrcal counts the corners that were never detected (weight -1 on input) as outliers, and its RMS
    # averages over them too: both recomputed over the detected corners
    return {"intrinsics": intrinsics, "extrinsics_rt_fromref": extrinsics, "frames_rt_toref": frames,
            "weights": observations[..., 2], "residuals": residuals, "calobject_warp": calobject_warp,
            "rms": float(np.sqrt((residuals[inliers] ** 2).sum(-1).mean())),
            "outliers": int((~inliers & ~missing).sum())}


if __name__ == "__main__":
    with np.load(sys.argv[1]) as f:
        result = solve(dict(f))
    np.savez(sys.argv[2], **result)
