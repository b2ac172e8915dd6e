"""The calibrate report (the stage's and `facestudio calibrate-images`'s): residual vectors over the image,
corner coverage, the rig in 3-D, the cross-validation difference between two halves of the captures, the
OpenCV and mrcal intrinsics' difference, and (synthetic recordings) the ray error against the ground truth
over every image."""

from __future__ import annotations

import numpy as np

from calibration.camera import Camera
from calibration.rig import ray_error_maps
from calibration.solve import Calibration, projection_difference
from pipeline.context import Report


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 4)
    return -(-n // cols), cols


def write_backend_difference(report: Report, opencv: list[Camera], mrcal: list[Camera]) -> None:
    """How far OpenCV's and mrcal's intrinsics disagree over the image, per camera (pixels)."""
    plt = _plt()
    pairs = list(zip(opencv, mrcal))[:4]
    fig, axes = plt.subplots(1, len(pairs), figsize=(3.6 * len(pairs), 2.9), squeeze=False)
    for ax, (a, b) in zip(axes[0], pairs):
        diff = projection_difference(a, b)
        im = ax.imshow(diff, extent=(0, a.width, a.height, 0), cmap="magma", vmin=0)
        ax.set_title(f"{a.id}: median {np.median(diff):.2f} px", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.04)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    report.image("opencv_vs_mrcal.png", fig, "Projection difference between the OpenCV and the mrcal intrinsics over the image.")
    plt.close(fig)


def write_ground_truth_rays(report: Report, cal: Calibration, cameras: list[Camera], truth: dict[str, Camera]) -> None:
    """Per camera, the angle between the published (`cameras`) and the true pixel ray over the image, degrees."""
    step = 10
    maps = ray_error_maps(cameras, truth, step)
    top = max(m.max() for m in maps.values())

    def draw(ax, c: str, size: tuple[int, int]) -> None:
        im = ax.imshow(maps[c], extent=(-step / 2, size[0] - step / 2, size[1] - step / 2, -step / 2), cmap="magma",
                       vmin=0, vmax=top)
        ax.set_title(f"{c}: max {maps[c].max():.4f} deg", fontsize=8)
        ax.figure.colorbar(im, ax=ax, fraction=0.04)

    _per_camera(report, cal, "ray_errors.png", "Ground truth: the angle between each pixel's calibrated and true viewing "
                "ray (degrees, one colour scale for all cameras) after aligning the camera centres to the true ones; "
                "a level common to every camera is that alignment's share. ray_err_deg is the largest.", draw)


def _residual_field(cal: Calibration) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Per camera: (observed pixels, residuals) of every view, from the joint solve where there is one."""
    field: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {c: [] for c in cal.intrinsics}
    if cal.rig is not None:
        for key, r in cal.rig.residuals.items():
            field[key[0]].append((cal.rig.points[key], r))
    else:
        for c, res in cal.intrinsics.items():
            field[c] = [(res.points[v], res.residuals[v]) for v in res.residuals]
    return field


def _per_camera(report: Report, cal: Calibration, name: str, caption: str, draw) -> None:
    """One panel per camera, `draw(ax, camera_id, (width, height))` filling each."""
    plt = _plt()
    cams = list(cal.intrinsics)
    rows, cols = _grid(len(cams))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
    for ax, c in zip(axes.ravel(), cams):
        draw(ax, c, cal.size[c])
        ax.tick_params(labelsize=6)
    for ax in axes.ravel()[len(cams):]:
        ax.axis("off")
    fig.tight_layout()
    report.image(name, fig, caption)
    plt.close(fig)


def write_figures(report: Report, cal: Calibration, crossval: dict[str, np.ndarray]) -> None:
    plt = _plt()
    field = _residual_field(cal)

    def residuals(ax, c: str, size: tuple[int, int]) -> None:
        for pts, r in field[c]:
            ax.quiver(pts[:, 0], pts[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=0.01,
                      width=0.003, color="tab:red")
        ax.set_xlim(0, size[0])
        ax.set_ylim(size[1], 0)
        ax.set_title(f"{c}: residuals x100", fontsize=8)
        ax.set_aspect("equal")

    def coverage(ax, c: str, size: tuple[int, int]) -> None:
        w, h = size
        pts = np.concatenate([v.detection.corners for v in cal.views[c]] or [np.zeros((0, 2))])
        hist, _, _ = np.histogram2d(pts[:, 1], pts[:, 0], bins=(12, 16), range=((0, h), (0, w)))
        ax.imshow(hist, extent=(0, w, h, 0), cmap="viridis")
        ax.set_title(f"{c}: corner coverage ({len(pts)})", fontsize=8)

    _per_camera(report, cal, "residuals.png",
                "Reprojection residuals (observed minus projected), magnified 100 times, per camera.", residuals)
    _per_camera(report, cal, "coverage.png",
                "Where the board corners fell in each image: empty regions leave the distortion unconstrained.", coverage)

    if cal.rig is not None:
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        for cam in cal.rig.cameras:
            c = cam.centre
            ax.scatter(*c, color="tab:blue", s=12)
            z = cam.R[2] * 0.08
            ax.plot([c[0], c[0] + z[0]], [c[1], c[1] + z[1]], [c[2], c[2] + z[2]], color="tab:blue")
            ax.text(*c, cam.id, fontsize=6)
        for T in cal.rig.T_world_board.values():
            ax.scatter(*T[:3, 3], color="tab:orange", s=6)
        ax.set_title("rig: cameras (blue, optical axes) and board poses (orange)", fontsize=8)
        report.image("rig.png", fig, "The calibrated rig in the first camera's frame, metres.")
        plt.close(fig)

    if crossval:
        shown = list(crossval)[:4]
        fig, axes = plt.subplots(1, len(shown), figsize=(3.6 * len(shown), 2.9), squeeze=False)
        for ax, c in zip(axes[0], shown):
            w, h = cal.size[c]
            im = ax.imshow(crossval[c], extent=(0, w, h, 0), cmap="magma", vmin=0)
            ax.set_title(f"{c}: max {crossval[c].max():.2f} px", fontsize=8)
            fig.colorbar(im, ax=ax, fraction=0.04)
            ax.tick_params(labelsize=6)
        fig.tight_layout()
        report.image("crossvalidation.png", fig, "Cross-validation: how far the intrinsics from two disjoint halves of the "
                                                  "captures disagree over the image (pixels).")
        plt.close(fig)
