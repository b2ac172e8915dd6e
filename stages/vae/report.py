"""The vae report: held-out reconstructions (input | output | error), the loss curves, an interpolation
between two expressions in latent space, and samples from the prior."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext


def write_report(ctx: StageContext, data, textures: np.ndarray, reconstructions: np.ndarray, heldout: np.ndarray,
                 mu: np.ndarray, vae, norm, result, p) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    held = np.flatnonzero(heldout)
    picks = held[np.linspace(0, len(held) - 1, min(p.samples, len(held))).astype(int)]
    fig, axes = plt.subplots(3, len(picks), figsize=(1.7 * len(picks), 5.2), squeeze=False)
    for i, k in enumerate(picks):
        error = np.abs(reconstructions[k] - textures[k]).mean(axis=2)
        axes[0][i].imshow(textures[k])
        axes[1][i].imshow(reconstructions[k])
        axes[2][i].imshow(np.clip(error * 4, 0, 1), cmap="magma", vmin=0, vmax=1)
        axes[0][i].set_title(f"{data.take[k]} {int(data.frame[k])}", fontsize=6)
    for ax, label in zip(axes[:, 0], ("held-out input", "reconstruction", "|error| x4")):
        ax.set_ylabel(label, fontsize=7)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    ctx.report.image("reconstructions.png", fig, "Held-out frames (whole blocks never trained on): input, reconstruction "
                     "from the latent mean, and the error.")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3))
    epochs = [h["epoch"] for h in result.history]
    for split in ("train", "val"):
        for name in ("total", "l1", "geometry"):
            values = [h[split].get(name, np.nan) for h in result.history]
            ax.plot(epochs, values, ("-" if split == "train" else "--"), lw=0.9, label=f"{split} {name}")
    if result.best_epoch:
        ax.axvline(result.best_epoch, color="k", ls=":", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    ctx.report.image("losses.png", fig, f"Losses per epoch (dotted: the best held-out epoch, kept); {result.stopped}.")
    plt.close(fig)

    # the most open and the most closed frame by the first PCA weight: the widest expression change in the data
    first, last = int(np.argmin(data.weights[:, 0])), int(np.argmax(data.weights[:, 0]))
    steps = np.linspace(0, 1, 8)[:, None]
    path = (1 - steps) * mu[first] + steps * mu[last]
    rng = np.random.default_rng(p.seed)
    prior = rng.standard_normal((8, mu.shape[1])).astype(np.float32)
    with torch.no_grad():
        strip = np.clip(norm.invert_texture(vae.decode(torch.from_numpy(path.astype(np.float32)))[0]), 0, 1)
        samples = np.clip(norm.invert_texture(vae.decode(torch.from_numpy(prior))[0]), 0, 1)
    fig, axes = plt.subplots(2, 8, figsize=(13, 3.6))
    for i in range(8):
        axes[0][i].imshow(strip[i])
        axes[1][i].imshow(samples[i])
        for ax in (axes[0][i], axes[1][i]):
            ax.axis("off")
    axes[0][0].set_title(f"{data.take[first]} {int(data.frame[first])}", fontsize=6)
    axes[0][-1].set_title(f"{data.take[last]} {int(data.frame[last])}", fontsize=6)
    fig.tight_layout()
    ctx.report.image("latent.png", fig, "Top: decoded along the straight line between two frames' latents (the extremes "
                     "of the first PCA weight). Bottom: decoded samples of the unit Gaussian prior.")
    plt.close(fig)
