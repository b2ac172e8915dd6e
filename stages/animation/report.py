"""The animation report: train/test curves (paper Fig. 6), predicted against true latent trajectories of held-out
sequences, decoded texture strips of a held-out word, the learned styles, and the style grid (paper Fig. 8)."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext

from .decode import decode_labels

GRID = np.linspace(-2, 2, 5)  # style coordinates of the style grid, in both dimensions


def _curves(ctx: StageContext, results: dict, window: int) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    names = {"next": "current + next label", "current": "current label only"}
    for context, result in results.items():
        epochs = [h["epoch"] for h in result.history]
        for split, style in (("train", "-"), ("val", "--")):
            for ax, key in zip(axes, ("z_rmse_b", "t_rmse_b")):
                ax.plot(epochs, [h[split][key] for h in result.history], style,
                        color="C0" if context == "next" else "C3",
                        label=f"{names[context]}, {'train' if split == 'train' else 'test'}")
    axes[0].set_ylabel("latent RMSE (normalised), per window")
    axes[1].set_ylabel("time-stamp RMSE, per window")
    for ax in axes:
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    ctx.report.image("curves.png", fig, "Training and test error per epoch (paper Fig. 6): the next latent and the next "
                     f"time-stamp, over training windows of {window} steps, the recorded latent given at the first and "
                     "the network's own fed back after it (one step: the paper's curves). Test: the held-out sequences' "
                     "windows, zero style.")
    plt.close(fig)


def _spectrum(ctx: StageContext, zn: list[np.ndarray], shown: int = 24) -> None:
    import matplotlib.pyplot as plt

    from .scores import latent_spectrum

    share, lag1 = latent_spectrum(zn)
    k = min(shown, len(share))
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.bar(np.arange(k), share[:k], color=plt.cm.viridis(np.clip(lag1[:k], 0, 1)))
    ax.set_xlabel("principal component of the normalised latents")
    ax.set_ylabel("share of the variance")
    twin = ax.twinx()
    twin.plot(np.arange(k), lag1[:k], "k.-", lw=0.8)
    twin.set_ylim(0, 1)
    twin.set_ylabel("lag-1 autocorrelation (dots)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    large = np.flatnonzero(share >= 0.05)  # the components that matter to the RMSE
    worst = int(large[np.argmin(lag1[large])]) if len(large) else 0
    ctx.report.image("latent_spectrum.png", fig,
                     "The latents' principal components over every sequence, coloured and dotted by their frame-to-frame "
                     "autocorrelation (smooth motion near 1, white noise near 0). Of those holding 5 % or more of the "
                     f"variance the least autocorrelated is number {worst} ({100 * share[worst]:.1f} %, "
                     f"{lag1[worst]:.2f}): a component with variance but little autocorrelation is mostly noise that the "
                     "labels cannot predict, often from upstream (a PCA weight the tracker moves though the recording does "
                     f"not). The latents' white-noise floor (`latent_noise_floor`): {ctx.metrics['latent_noise_floor']:.3f}.")
    plt.close(fig)


def _shade_segments(ax, script, labels: list[str]) -> None:
    for k, (s, e, lab) in enumerate(script.segments()):
        a, b = s - script.frames[0], e - script.frames[0]
        ax.axvspan(a - 0.5, b - 0.5, color="0.9" if k % 2 else "white", zorder=0)
        ax.text((a + b) / 2 - 0.5, 1.0, labels[lab], transform=ax.get_xaxis_transform(), ha="center", va="bottom",
                fontsize=6)


def _trajectories(ctx: StageContext, p, corpus, zn: list[np.ndarray], test: np.ndarray, predicted: dict,
                  labels: list[str]) -> None:
    import matplotlib.pyplot as plt

    train = np.concatenate([zn[i] for i in np.flatnonzero(~test)])
    _, _, vt = np.linalg.svd(train - train.mean(0), full_matrices=False)
    directions = vt[:3]
    test_idx = np.flatnonzero(test)
    picks = list(range(len(test_idx)))[:p.samples]
    fig, axes = plt.subplots(len(directions), len(picks), figsize=(3.2 * len(picks), 5.6), squeeze=False)
    for col, j in enumerate(picks):
        i = test_idx[j]
        for row, d in enumerate(directions):
            ax = axes[row][col]
            _shade_segments(ax, corpus.scripts[i], labels)
            ax.plot(zn[i] @ d, "k-", lw=1.5, label="recorded (vae latent)")
            ax.plot(predicted["next"][j] @ d, "C0-", label="predicted, current + next label")
            if "current" in predicted:
                ax.plot(predicted["current"][j] @ d, "C3:", label="predicted, current label only")
            ax.tick_params(labelsize=6)
            if col == 0:
                ax.set_ylabel(f"latent PC {row + 1}", fontsize=7)
        axes[-1][col].set_xlabel(f"frame of {corpus.ids[i]}", fontsize=7)
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    ctx.report.image("trajectories.png", fig, "Held-out sequences decoded with their true timing from a zero start: the "
                     "latent along the training latents' first three principal directions, against the recorded one.")
    plt.close(fig)


def _strip(ctx: StageContext, corpus, zn: list[np.ndarray], test: np.ndarray, predicted: dict, vae, norm) -> None:
    import matplotlib.pyplot as plt

    test_idx = np.flatnonzero(test)
    words = [j for j, i in enumerate(test_idx) if corpus.kinds[i] == "speech"] or [0]
    j = words[0]
    i = test_idx[j]
    frames = np.arange(1, len(zn[i]), 2)
    rows = [("recorded (vae decode)", zn[i])] + [(f"predicted ({c})", predicted[c][j]) for c in predicted]
    fig, axes = plt.subplots(len(rows), len(frames), figsize=(0.9 * len(frames), 1.0 * len(rows) + 0.4), squeeze=False)
    for r, (name, z) in enumerate(rows):
        textures, _ = vae.decode(norm.invert(z[frames]))
        for c, tex in enumerate(textures):
            axes[r][c].imshow(tex)
            axes[r][c].set_xticks([])
            axes[r][c].set_yticks([])
        axes[r][0].set_ylabel(name, fontsize=6)
    for c, f in enumerate(frames):
        axes[0][c].set_title(str(int(corpus.scripts[i].frames[f])), fontsize=6)
    fig.suptitle(f"{corpus.ids[i]}: every second frame", fontsize=8)
    fig.tight_layout()
    ctx.report.image("strip.png", fig, "A held-out word, decoded to ROI textures: the recorded frames' latents through the "
                     "vae's decoder, and the network's predictions with the true timing.")
    plt.close(fig)


def _styles(ctx: StageContext, corpus, styles: np.ndarray, style_of: np.ndarray) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 3.6))
    for kind, colour in (("speech", "C0"), ("expression", "C1")):
        idx = [i for i, k in enumerate(corpus.kinds) if k == kind and style_of[i] >= 0]
        if idx:
            pts = styles[style_of[idx]]
            ax.scatter(pts[:, 0], pts[:, 1], c=colour, s=14, label=kind)
    ax.set_xlabel("style x")
    ax.set_ylabel("style y")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    ctx.report.image("styles.png", fig, "The style vector learned for each training sequence (pulled towards a standard normal).")
    plt.close(fig)


def _style_grid(ctx: StageContext, p, net, vae, norm, labels: list[str], rest: int) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(GRID), len(GRID) * len(p.style_grid), figsize=(1.0 * len(GRID) * len(p.style_grid), 5.4),
                             squeeze=False)
    for g, name in enumerate(p.style_grid):
        lab = labels.index(name)
        for r, y in enumerate(GRID[::-1]):
            for c, x in enumerate(GRID):
                d = decode_labels(net, [rest, lab, rest], rest, np.array([x, y], np.float32))
                inside = np.flatnonzero(d.label == lab)
                k = inside[len(inside) // 2] if len(inside) else len(d.z) // 2
                tex, _ = vae.decode(norm.invert(d.z[k]))
                ax = axes[r][g * len(GRID) + c]
                ax.imshow(tex)
                ax.set_xticks([])
                ax.set_yticks([])
                if r == len(GRID) - 1:
                    ax.set_xlabel(f"{x:+.0f}", fontsize=6)
                if c == 0:
                    ax.set_ylabel(f"{y:+.0f}", fontsize=6)
        axes[0][g * len(GRID) + len(GRID) // 2].set_title(f"{name}: style x (columns), y (rows)", fontsize=7)
    fig.tight_layout()
    ctx.report.image("style_grid.png", fig, "The style grid (paper Fig. 8): a viseme and an expression decoded at the middle "
                     "of their segment for style coordinates from -2 to +2 in both dimensions.")
    plt.close(fig)


def write_report(ctx: StageContext, p, corpus, zn: list[np.ndarray], test: np.ndarray, predicted: dict, results: dict,
                 vae, norm, labels: list[str], styles: np.ndarray, style_of: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    net = results["next"].models["animation"]
    m = ctx.metrics
    lines = [f"{m['sequences']} sequences, {m['sequences_test']} held out whole ({m['steps_train']} training steps).",
             f"Held-out latent RMSE (normalised, true timing, decoded from a zero start): **{m['rmse_test']:.3f}**"
             + (f" against {m['rmse_test_current_only']:.3f} with the current label only." if "rmse_test_current_only" in m
                else "."),
             f"Mouth landmarks (3-D, against the tracked mesh): **{m['mouth_err_mm_test']:.2f} mm**"
             + (f", current label only {m['mouth_err_mm_test_current_only']:.2f} mm" if "mouth_err_mm_test_current_only" in m
                else "") + f"; the vae's own reconstruction of the recorded frames: {m['mouth_err_mm_test_vae']:.2f} mm.",
             f"The network's own timing: {m['duration_err_frames']:.2f} frames mean error per label, total length "
             f"{m['length_ratio_test']:.2f} x the annotated."]
    if "rmse_floor_pose_eyes" in m:
        lines.append(f"Ground truth: the head's pose and the eyes, which the actor moves whatever the labels say, leave any "
                     f"predictor from the labels a latent RMSE of about **{m['rmse_floor_pose_eyes']:.3f}** at least (an "
                     f"estimate, from a fit); the true state of the face (controls, pose, eyes) explains "
                     f"{100 * m['latent_state_explained']:.0f} % of the latents' variance, the rest is noise from upstream "
                     "or what the fit misses (docs/stages/animation.md).")
    ctx.report.text("\n\n".join(lines), "Summary")
    rows = []
    test_idx = np.flatnonzero(test)
    for j, i in enumerate(test_idx):
        row = {"sequence": corpus.ids[i], "kind": corpus.kinds[i], "frames": len(zn[i]),
               "labels": " ".join(labels[lab] for _, _, lab in corpus.scripts[i].segments())}
        for c, z in predicted.items():
            row[f"rmse ({c})"] = round(float(np.sqrt(np.mean((z[j][1:] - zn[i][1:]) ** 2))), 3)
        rows.append(row)
    ctx.report.table(rows, "Held-out sequences")
    _curves(ctx, results, p.window)
    _spectrum(ctx, zn)
    _trajectories(ctx, p, corpus, zn, test, predicted, labels)
    _strip(ctx, corpus, zn, test, predicted, vae, norm)
    _styles(ctx, corpus, styles, style_of)
    _style_grid(ctx, p, net, vae, norm, labels, labels.index(p.rest_label))
