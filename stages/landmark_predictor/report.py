"""The landmark_predictor report: the learning curve (train and held-out error against faces used),
the training figures, and a few annotated faces with the trained model's points beside the clicks."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext

from .model import ACTOR_FILE, TrainedPredictor


def write_report(ctx: StageContext, trained: TrainedPredictor, images: list[np.ndarray], points: np.ndarray,
                 heldout: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ctx.report.table([{"faces": trained.faces, "held out": int(heldout.sum()), "train nme_io": trained.train_nme,
                       "held-out nme_io": trained.heldout_nme, **trained.options}], title="actor predictor")
    fig, ax = plt.subplots(figsize=(5, 3))
    faces = [r["faces"] for r in trained.curve]
    ax.plot(faces, [r["train_nme"] for r in trained.curve], "o-", label="train")
    if all("heldout_nme" in r for r in trained.curve):
        ax.plot(faces, [r["heldout_nme"] for r in trained.curve], "s-", label="held out")
    ax.set_xlabel("training faces")
    ax.set_ylabel("nme_io")
    ax.grid(alpha=0.3)
    ax.legend()
    ctx.report.image("learning_curve.png", fig, "Error of the actor predictor against the number of annotated faces it "
                     "trained on: a held-out curve still falling says more annotation would pay.")
    plt.close(fig)

    predictor = trained.predictor(ctx.out_dir)
    shown = np.flatnonzero(heldout)[:4] if heldout.any() else np.arange(min(4, len(images)))
    if not len(shown):
        return
    fig, axes = plt.subplots(1, len(shown), figsize=(3 * len(shown), 3), squeeze=False)
    for ax, i in zip(axes[0], shown):
        box = trained.convention.box(points[i])
        predicted = predictor.predict(images[i], box)
        ax.imshow(images[i])
        ax.plot(points[i, :, 0], points[i, :, 1], ".", ms=2, color="lime", label="annotated")
        ax.plot(predicted[:, 0], predicted[:, 1], "+", ms=3, color="red", label="predicted")
        lo, size = box[:2], box[2:]
        pad = 0.15 * size
        ax.set_xlim(lo[0] - pad[0], lo[0] + size[0] + pad[0])
        ax.set_ylim(lo[1] + size[1] + pad[1], lo[1] - pad[1])
        ax.axis("off")
    axes[0][0].legend(fontsize=6, loc="lower left")
    ctx.report.image("heldout_faces.png", fig, f"Held-out annotated faces: the clicks (green) and {ACTOR_FILE}'s points (red).")
    plt.close(fig)
