"""The landmarks report: sample frames per camera with the points coloured by confidence, detection and
box sources per camera, the confidence histogram, the least confident camera-frames (the ones to
correct with `facestudio landmarks-export`), and with ground truth nme_io per camera and landmark group."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext
from stages.landmark_predictor.ert import GROUPS

from .multiview import BOX_SOURCES, FrameLandmarks
from .params import LandmarksParams
from .scoring import nme_by_camera_and_group


def least_confident(takes: dict[str, tuple[FrameLandmarks, dict]], cameras: list[str], n: int) -> list[dict]:
    """The n camera-frames with the lowest mean confidence: take, frame, camera, confidence, box source."""
    rows = []
    for take, (r, extras) in takes.items():
        mean = r.confidence.mean(axis=-1)  # (T, C)
        frames = extras.get("frames", np.arange(len(mean)))
        order = np.argsort(mean, axis=None)[:n]
        t, c = np.unravel_index(order, mean.shape)
        rows += [{"take": take, "frame": int(frames[i]), "camera": cameras[j], "confidence": float(mean[i, j]),
                  "box": BOX_SOURCES[int(r.box_source[i, j])]} for i, j in zip(t, c)]
    return sorted(rows, key=lambda row: row["confidence"])[:n]


def write_report(ctx: StageContext, session, takes: dict[str, tuple[FrameLandmarks, dict]], p: LandmarksParams) -> None:
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cameras = list(session.cameras)
    results = [r for r, _ in takes.values()]
    detected = np.concatenate([np.isfinite(r.points).all(axis=(2, 3)) for r in results])  # (T, C)
    sources = np.concatenate([r.box_source for r in results])
    confidence = np.concatenate([r.confidence for r in results])  # (T, C, 68)
    rows = []
    for c, cam in enumerate(cameras):
        row = {"camera": cam, "detect rate": float(detected[:, c].mean()),
               "mean confidence": float(confidence[:, c].mean())}
        row.update({f"boxes {s}": int((sources[:, c] == i).sum()) for i, s in enumerate(BOX_SOURCES)})
        rows.append(row)
    ctx.report.table(rows, title="per camera")

    fig, axes = plt.subplots(1, 2, figsize=(10, 3))
    bottom = np.zeros(len(cameras))
    for i, s in enumerate(BOX_SOURCES):
        counts = (sources == i).mean(axis=0)
        axes[0].bar(range(len(cameras)), counts, bottom=bottom, label=s)
        bottom += counts
    axes[0].set_xticks(range(len(cameras)), cameras, rotation=60, fontsize=6)
    axes[0].set_ylabel("share of frames")
    axes[0].set_title("where each camera's boxes came from", fontsize=9)
    axes[0].legend(fontsize=6)
    axes[1].hist(confidence.ravel(), bins=40, range=(0, 1), color="tab:blue")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("confidence of a point in a view")
    axes[1].set_title("confidence histogram", fontsize=9)
    fig.tight_layout()
    ctx.report.image("detection.png", fig, "Box sources per camera (hog: the detector; previous: the head of the frame "
                     "before; projected: triangulated from the other cameras; none: no face) and the confidences.")
    plt.close(fig)

    if p.overlays_per_camera:
        take = next(iter(takes))
        r, extras = takes[take]
        frames = extras.get("frames", np.arange(len(r.points)))
        picks = np.linspace(0, len(frames) - 1, p.overlays_per_camera).round().astype(int)
        shown = cameras[:12]
        fig, axes = plt.subplots(len(picks), len(shown), figsize=(1.9 * len(shown), 1.9 * len(picks)), squeeze=False)
        for row, t in enumerate(picks):
            for c, cam in enumerate(shown):
                ax = axes[row][c]
                ax.axis("off")
                bgr = cv2.imread(str(ctx.inputs["capture"].file(f"frames/{take}/{cam}/{int(frames[t]):06d}.png")))
                ax.imshow(bgr[:, :, ::-1])
                if np.isfinite(r.points[t, c]).all():
                    ax.scatter(r.points[t, c, :, 0], r.points[t, c, :, 1], c=r.confidence[t, c], s=3, cmap="RdYlGn",
                               vmin=0, vmax=1)
                    box = r.boxes[t, c]
                    pad = 0.2 * box[2]
                    ax.set_xlim(box[0] - pad, box[0] + box[2] + pad)
                    ax.set_ylim(box[1] + box[3] + pad, box[1] - pad)
                ax.set_title(f"{cam} {int(frames[t])}", fontsize=6)
        fig.tight_layout()
        ctx.report.image("overlays.png", fig, f"{take}: the points of sample frames in every camera, coloured by "
                         "confidence (red 0, green 1).")
        plt.close(fig)

    worst = least_confident(takes, cameras, p.worst_listed)
    if worst:
        ctx.report.table(worst, title="least confident camera-frames (facestudio landmarks-export --worst N writes "
                                      "them for correction)")
    if all("nme_points" in e for _, e in takes.values()):
        ctx.report.table(nme_by_camera_and_group(takes, cameras, GROUPS),
                         title="ground truth: nme_io per camera and landmark group (frames not annotated for training)")
        m = ctx.metrics
        ctx.report.text(f"nme_io {m['nme_io']:.4f} with the {'actor' if m.get('actor_predictor') else 'pretrained'} "
                        f"predictor, {m['nme_io_pretrained']:.4f} for the pretrained model on the same frames, "
                        f"{m['nme_io_triangulated']:.4f} for the triangulated points projected back "
                        f"({m['scored_camera_frames']} camera-frames).", title="accuracy")
    ctx.report.table([{k: ctx.metrics[k] for k in ("ms_per_face", "ms_per_camera_frame", "detect_rate", "reprojection_px",
                                                  "camera_frames") if k in ctx.metrics}], title="timings and rates")
