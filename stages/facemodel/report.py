"""The facemodel report: explained variance, the UV atlas with the ROI, and where each mode moves the face."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.context import StageContext

from .model import FaceModel


def write_report(ctx: StageContext, model: FaceModel, face_rig_folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    k = model.basis.shape[0]
    explained = model.explained
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(np.arange(1, len(explained) + 1), explained * 100, "o-", ms=3)
    ax.axvline(k, color="tab:red", lw=1, ls="--")
    ax.set_xlabel("components")
    ax.set_ylabel("explained deformation energy, %")
    ax.set_title(f"{k} components explain {explained[k - 1] * 100:.1f} %")
    ax.grid(alpha=0.3)
    ctx.report.image("explained_variance.png", fig,
                     f"Cumulative explained energy of the {len(model.target_names)} face rig targets.")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 5))
    albedo = face_rig_folder / "albedo.png"
    if albedo.exists():
        ax.imshow(plt.imread(albedo), extent=(0, 1, 0, 1))
    ax.triplot(model.uvs[:, 0], model.uvs[:, 1], model.faces, lw=0.1, color="k", alpha=0.3)
    u0, v0, u1, v1 = model.roi
    ax.add_patch(Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, color="tab:red", lw=1.5))
    ax.plot(*model.uvs[model.landmarks].T, ".", color="tab:green", ms=3)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title("UV atlas, 68 landmarks, texture ROI (red)")
    ctx.report.image("uv_roi.png", fig, f"ROI u {u0:.3f}-{u1:.3f}, v {v0:.3f}-{v1:.3f}.")
    plt.close(fig)

    shown = min(k, 6)
    fig, axes = plt.subplots(1, shown, figsize=(2.2 * shown, 2.4), squeeze=False)
    for i, ax in enumerate(axes[0]):
        magnitude = np.linalg.norm(model.basis[i], axis=1)
        ax.scatter(model.x0[:, 0], model.x0[:, 1], c=magnitude, s=0.3, cmap="magma")
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(f"mode {i + 1}", fontsize=9)
    ctx.report.image("modes.png", fig, "How far each of the first modes moves each vertex (frontal view).")
    plt.close(fig)
    ctx.report.table([{"component": i + 1, "singular value": float(model.singular_values[i]),
                       "cumulative %": float(explained[i] * 100)} for i in range(k)], title="components")
