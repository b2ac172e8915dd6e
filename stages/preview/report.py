"""The preview report: each clip (beside the recorded frames where the recording holds the word), a contact sheet
of each, and where the synthesis time goes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.context import StageContext

CONTEXT_FRAMES = 6  # recorded rest frames shown before and after the word


def recorded_frames(capture: Path, labelled, text: str | None, camera: str) -> np.ndarray | None:
    """(T, H, W, 3) uint8: the recorded frames of the first sequence that speaks `text` (one word), seen by `camera`."""
    import cv2

    if not text or len(text.split()) != 1:
        return None
    seq = next((q for q in labelled.sequences if q.text.lower() == text.lower()), None)
    if seq is None:
        return None
    frames = labelled.takes[seq.take].frames
    paths = [capture / "frames" / seq.take / camera / f"{f:06d}.png"
             for f in range(max(0, seq.start - CONTEXT_FRAMES), min(frames, seq.end + CONTEXT_FRAMES))]
    if not paths or not all(p.is_file() for p in paths):
        return None
    return np.stack([cv2.imread(str(p), cv2.IMREAD_COLOR)[:, :, ::-1] for p in paths])


def _caption(image: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(image)
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def side_by_side(synthesised: np.ndarray, recorded: np.ndarray) -> np.ndarray:
    """Synthesised | recorded, the recorded frames resampled (nearest) to the synthesised clip's length."""
    pick = np.round(np.linspace(0, len(recorded) - 1, len(synthesised))).astype(int)
    h = min(synthesised.shape[1], recorded.shape[1])
    return np.stack([np.hstack([_caption(s[:h].copy(), "synthesised"), _caption(recorded[i][:h].copy(), "recorded")])
                     for s, i in zip(synthesised, pick)])


def write_report(ctx: StageContext, made: list, rows: list[dict], p) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = ctx.metrics
    ctx.report.text(
        f"{m['clips']} clips, {m['frames']} frames, through camera {m['camera']}. The whole synthesis (animation "
        f"steps, vae decode, paste into the actor's texture, posed mesh, OpenGL render) runs at **{m['fps']:.1f} fps** "
        f"on this machine (the paper: 40 fps on a desktop GPU); the first frame comes {m['first_frame_ms']:.0f} ms after "
        "the labels. Clips with a recorded word show the recording beside (resampled to the clip's length).",
        "Summary")
    for (item, clip, recorded), row in zip(made, rows):
        ctx.report.video(row["clip"], ctx.out_dir / "clips" / row["clip"], f"{item['name']}: {' '.join(item['labels'])}")
        images = clip.frames.images
        pick = np.round(np.linspace(0, len(images) - 1, min(p.sheet_frames, len(images)))).astype(int)
        lines = [("synthesised", images[pick])]
        if recorded is not None:
            lines.append(("recorded", recorded[np.round(np.linspace(0, len(recorded) - 1, len(pick))).astype(int)]))
        fig, axes = plt.subplots(len(lines), len(pick), figsize=(1.3 * len(pick), 1.2 * len(lines) + 0.3), squeeze=False)
        for r, (label, frames) in enumerate(lines):
            for c, image in enumerate(frames):
                axes[r][c].imshow(image)
                axes[r][c].set_xticks([])
                axes[r][c].set_yticks([])
                if r == 0:
                    axes[r][c].set_title(f"{pick[c]} {clip.frame_labels[pick[c]]}", fontsize=6)
            axes[r][0].set_ylabel(label, fontsize=7)
        fig.tight_layout()
        ctx.report.image(row["clip"].replace(".mp4", ".png"), fig, f"{item['name']}: frames spread over the clip, "
                         "titled with their frame and label.")
        plt.close(fig)
    ctx.report.table([{"clip": r["name"], "frames": r["frames"], "fps": round(r["fps"], 1),
                       **{f"{k} ms/frame": round(1000 * v / r["frames"], 2) for k, v in r["seconds"].items()}}
                      for r in rows], "Where the synthesis time goes")
