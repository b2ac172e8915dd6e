"""The annotations report: label timelines per take, sequence counts, the files not read, and the diff to the
previous version."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext


def write_report(ctx: StageContext, takes: dict, labels: list[str], fps: float, diff: list[dict] | None,
                 not_read: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if takes:
        cmap = plt.get_cmap("tab20", len(labels))
        fig, axes = plt.subplots(len(takes), 1, figsize=(10, 0.9 + 0.7 * len(takes)), squeeze=False)
        for ax, (take, info) in zip(axes[:, 0], takes.items()):
            for q in info["sequences"]:
                for f0, f1, lid in q["segments"]:
                    ax.broken_barh([(f0 / fps, (f1 - f0) / fps)], (0, 1), color=cmap(lid))
                    ax.text((f0 + f1) / 2 / fps, 0.5, labels[lid].strip("<>")[:4], ha="center", va="center", fontsize=6)
            ax.set_xlim(0, info["frames"] / fps)
            ax.set_yticks([])
            ax.set_ylabel(take, rotation=0, ha="right", fontsize=8)
        axes[-1, 0].set_xlabel("seconds")
        fig.tight_layout()
        ctx.report.image("label_timelines.png", fig, "Imported labels per take (visemes and expressions), in seconds.")
        plt.close(fig)
    ctx.report.table([{"take": t, "file": i["file"], "frames": i["frames"], "sequences": len(i["sequences"]),
                       "frames labelled": int(np.count_nonzero(np.asarray(i["labels"]) >= 0))}
                      for t, i in takes.items()], title="takes")
    if not_read:
        ctx.report.text("\n".join(f"- {line}" for line in not_read), title=f"files not read ({len(not_read)})")
    if diff is None:
        ctx.report.text("No previous version of these annotations in this store.", title="changes")
    elif not diff:
        ctx.report.text("No segment changed since the previous version.", title="changes")
    else:
        ctx.report.table([{"take": d["take"], "change": d["change"],
                           "before": _segment(d["before"], labels), "after": _segment(d["after"], labels)} for d in diff],
                         title=f"changes since the previous version ({len(diff)})")


def _segment(seg: list | None, labels: list[str]) -> str:
    return "" if seg is None else f"{labels[seg[2]]} frames {seg[0]}-{seg[1] - 1}"
