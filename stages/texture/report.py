"""The texture report: label maps in UV, a texture strip over time, the seam error before and after levelling,
how often triangles change camera, the energy per sweep, and the held-out view beside its real frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.context import StageContext

from .params import TextureParams


def label_image(labels: np.ndarray, texmap, cameras: int) -> np.ndarray:
    """(size, size, 3) float: each texel coloured by its triangle's camera (black: none)."""
    import matplotlib

    palette = matplotlib.colormaps["tab20"](np.arange(max(cameras, 1)) % 20)[:, :3]
    out = np.zeros((texmap.size, texmap.size, 3))
    lab = labels[texmap.face]
    ok = lab >= 0
    out[texmap.rows[ok], texmap.cols[ok]] = palette[lab[ok]]
    return out


def write_report(ctx: StageContext, session, summaries: dict[str, dict], p: TextureParams) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.facemodel.model import FaceModel

    from .artifact import TextureArtifact
    from .synthesis import texel_map

    art = TextureArtifact.load(ctx.out_dir)
    model = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    texmap = texel_map(model.uvs, model.faces, p.size)
    take = next(iter(summaries))
    labels = art.labels(take)
    textured = np.flatnonzero(labels.textured)
    if len(textured):
        picks = textured[np.linspace(0, len(textured) - 1, min(p.strip_frames, len(textured))).astype(int)]
        fig, axes = plt.subplots(2, len(picks), figsize=(1.9 * len(picks), 4.0), squeeze=False)
        for i, f in enumerate(picks):
            axes[0][i].imshow(art.texture(take, int(f)))
            axes[0][i].set_title(f"frame {f}", fontsize=7)
            axes[1][i].imshow(label_image(labels.labels[f].astype(np.int64), texmap, len(session.cameras)))
            for ax in (axes[0][i], axes[1][i]):
                ax.axis("off")
        fig.suptitle(f"{take}: textures over time (top) and the camera each triangle is textured from (bottom)", fontsize=8)
        fig.tight_layout()
        ctx.report.image("strip.png", fig, f"{take}: the texture strip and its label maps (colour = camera, black = unseen).")
        plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(12, 3))
    names = list(summaries)
    x = np.arange(len(names))
    axes[0].bar(x - 0.2, [summaries[t]["seam_err_before"] for t in names], 0.4, label="before levelling")
    axes[0].bar(x + 0.2, [summaries[t]["seam_err"] for t in names], 0.4, label="after")
    axes[0].set_xticks(x, names, rotation=30, fontsize=6)
    axes[0].set_ylabel("seam error (mean |dRGB|)")
    axes[0].legend(fontsize=6)
    for t in names:
        lab = art.labels(t).labels
        both = (lab[1:] >= 0) & (lab[:-1] >= 0)
        change = np.where(both.any(axis=1), ((lab[1:] != lab[:-1]) & both).sum(axis=1) / np.maximum(both.sum(axis=1), 1), np.nan)
        axes[1].plot(np.arange(1, len(lab)), change, lw=0.8, label=t)
    axes[1].axhline(0.02, color="red", ls=":", lw=0.8)
    axes[1].set_xlabel("frame")
    axes[1].set_ylabel("triangles changing camera")
    axes[1].legend(fontsize=5)
    history = labels.energy_history
    for w in range(len(history)):
        axes[2].plot(history[w], marker=".", lw=0.6)
    axes[2].set_xlabel("sweep")
    axes[2].set_ylabel(f"energy per window ({take})")
    fig.tight_layout()
    ctx.report.image("solve.png", fig, "Seam error before and after levelling per take; the fraction of triangles changing "
                     "camera between frames (target 0.02, red); the energy of each window after each alpha-expansion sweep.")
    plt.close(fig)

    chunk = next((c for c in ctx.chunks if c.items[0].id == take), None)
    views = [(m, Path(chunk.path) / take / f"heldout_{m}.npz") for m in ("expansion", "no_temporal", "argmin")] if chunk else []
    views = [(m, f) for m, f in views if f.is_file()]
    if views:
        fig, axes = plt.subplots(1, len(views) + 1, figsize=(3.2 * (len(views) + 1), 2.8))
        for i, (method, f) in enumerate(views):
            with np.load(f) as d:
                rendered, real, mask = d["rendered"].astype(np.float32), d["real"].astype(np.float32), d["mask"]
            if i == 0:
                axes[0].imshow(np.clip(real, 0, 1))
                axes[0].set_title(f"{summaries[take]['heldout']}: real frame", fontsize=7)
            shown = np.where(mask[..., None], rendered, real * 0.3)
            axes[i + 1].imshow(np.clip(shown, 0, 1))
            psnr = summaries[take]["evaluation"].get(method)
            axes[i + 1].set_title(f"{method}: {psnr:.1f} dB (mean of the take's evaluated frames)", fontsize=7)
        for ax in axes:
            ax.axis("off")
        fig.tight_layout()
        ctx.report.image("heldout.png", fig, "The held-out camera (left out of the labelling): its real frame, and the "
                         "textured tracked mesh rendered into it for the full energy and the two baselines "
                         "(outside the face dimmed).")
        plt.close(fig)
    ctx.report.table([{"take": t, "frames": s["frames"], "label change": s["energy"]["label_change_frac"],
                       "seam err before": s["seam_err_before"], "seam err": s["seam_err"],
                       "held-out PSNR dB": s["evaluation"].get("expansion"), "argmin dB": s["evaluation"].get("argmin"),
                       "no temporal dB": s["evaluation"].get("no_temporal"), "unseen": s["unseen"],
                       "seconds": s["wall_seconds"]} for t, s in summaries.items()], title="per take")
