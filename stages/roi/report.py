"""The roi report: the ROI rectangle on a full texture, and a grid of the training crops over the takes."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext


def write_report(ctx: StageContext, data, textures, model, p) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from .crop import roi_pixels

    take, frame = str(data.take[0]), int(data.frame[0])
    full = textures.texture(take, frame)
    row0, row1, col0, col1 = roi_pixels(data.roi, full.shape[0])
    picks = np.linspace(0, len(data.textures) - 1, min(p.samples, len(data.textures))).astype(int)
    columns = max(2, (len(picks) + 1) // 2 + 1)
    fig, axes = plt.subplots(2, columns, figsize=(2.0 * columns, 4.2), squeeze=False)
    axes[0][0].imshow(full)
    axes[0][0].add_patch(Rectangle((col0 - 0.5, row0 - 0.5), col1 - col0, row1 - row0, fill=False, color="yellow", lw=1))
    axes[0][0].set_title(f"{take} frame {frame}: the ROI", fontsize=7)
    cells = [ax for row in axes for ax in row][1:]
    for ax, i in zip(cells, picks):
        ax.imshow(data.textures[i])
        ax.set_title(f"{data.take[i]} {int(data.frame[i])}", fontsize=6)
    for ax in [a for row in axes for a in row]:
        ax.axis("off")
    fig.tight_layout()
    ctx.report.image("crops.png", fig, f"The texture-space ROI (yellow) and {len(picks)} of the {len(data.textures)} "
                     f"training crops ({data.size} x {data.size}).")
    plt.close(fig)
