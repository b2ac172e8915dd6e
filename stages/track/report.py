"""The track report: pose and weight curves over time, the landmark residual per frame and per camera, the
tracked mesh projected onto sample frames, the frames that did not converge; with ground truth the errors."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext
from stages.facemodel.model import FaceModel

from .artifact import TakeTrack
from .params import TrackParams


def write_report(ctx: StageContext, session, model: FaceModel, takes: dict[str, tuple[TakeTrack, dict]],
                 p: TrackParams, surface: np.ndarray | None = None,
                 offsets: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                 own_offsets: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
    """surface (K,): each component's share of motion on the face surface, for the per-component table; offsets:
    the level taken off each take (level.level_tracks), and own_offsets each take's own mean offset of the full solve
    against its landmark fits, for their table."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from calibration.exports import read_cameras_json
    from stages.facemodel.posing import posed_mesh

    from .scoring import component_errors

    for take, (track, extras) in takes.items():
        rows = 4 if "rot_err_deg" in extras else 3
        fig, axes = plt.subplots(rows, 1, figsize=(8, 2.0 * rows), sharex=True)
        t = np.arange(len(track.pose))
        axes[0].plot(t, track.pose[:, :3] * 1000)
        axes[0].set_ylabel("translation, mm")
        axes[0].legend(["x", "y", "z"], fontsize=6, ncol=3)
        axes[1].plot(t, track.b[:, :5])
        axes[1].set_ylabel("b (first 5)")
        axes[2].plot(t, track.rmse_px, color="k")
        axes[2].scatter(t[~track.converged & track.tracked], track.rmse_px[~track.converged & track.tracked], color="red",
                        s=10, label="not converged")
        axes[2].set_ylabel("landmark RMS, px")
        if rows == 4:
            axes[3].plot(t, extras["vertex_rmse_mm"], label="vertex RMS, mm")
            axes[3].plot(t, extras["basis_floor_mm"], "--", label="basis floor, mm")
            axes[3].plot(t, extras["rot_err_deg"] * 10, ":", label="rotation error x10, deg")
            axes[3].legend(fontsize=6)
        axes[-1].set_xlabel("frame")
        fig.tight_layout()
        ctx.report.image(f"curves_{take}.png", fig, f"{take}: pose, weights, the landmark residual per frame"
                         + (" and the errors against the ground truth" if rows == 4 else "") + ".")
        plt.close(fig)

    take, (track, _) = next(iter(takes.items()))
    by_id = {c.id: c for c in read_cameras_json(ctx.inputs["calibrate"].file("cameras.json"))}
    shown = [session.cameras[i] for i in np.linspace(0, len(session.cameras) - 1, min(3, len(session.cameras))).astype(int)]
    picks = [int(f) for f in np.flatnonzero(track.tracked)[np.linspace(0, track.tracked.sum() - 1, p.overlays).astype(int)]] \
        if p.overlays and track.tracked.any() else []
    if picks:
        fig, axes = plt.subplots(len(picks), len(shown), figsize=(3 * len(shown), 2.4 * len(picks)), squeeze=False)
        edges = model.faces[:, [0, 1]]
        for r, f in enumerate(picks):
            world = posed_mesh(model.x0, model.basis, track.pose[f], track.b[f])
            for c, cam_id in enumerate(shown):
                cam = by_id[cam_id]
                ax = axes[r][c]
                img = cv2.imread(str(ctx.inputs["capture"].file(f"frames/{take}/{cam_id}/{f:06d}.png")))[:, :, ::-1]
                ax.imshow(img)
                px = cam.project(world)
                ax.add_collection(LineCollection(px[edges[::3]], colors="cyan", linewidths=0.2, alpha=0.6))
                lm = px[model.landmarks]
                ax.plot(lm[:, 0], lm[:, 1], ".", color="yellow", ms=2)
                ax.set_xlim(0, cam.width)
                ax.set_ylim(cam.height, 0)
                ax.set_title(f"{cam_id} frame {f}", fontsize=7)
                ax.axis("off")
        fig.tight_layout()
        ctx.report.image("overlays.png", fig, f"{take}: the tracked mesh (a third of its edges) and its landmark "
                         "vertices projected into sample frames.")
        plt.close(fig)
    extras = [e for _, e in takes.values()]
    if "b_true" in extras[0] and np.isfinite(extras[0]["b_true"]).any():
        tracked = np.concatenate([tr.tracked for tr, _ in takes.values()])
        b_true = np.concatenate([e["b_true"] for e in extras])[tracked]
        blend = component_errors(np.concatenate([tr.b for tr, _ in takes.values()])[tracked], b_true, surface)
        floor = component_errors(np.concatenate([e["b_surface"] for e in extras])[tracked], b_true, surface)
        ctx.report.table([{"component": k, "spread over the recording": float(blend["spread"][k]),
                           "on the face surface": "" if surface is None else float(surface[k]),
                           "rms error, spreads": float(blend["rms"][k]) if blend["used"][k] else "",
                           "bias, spreads": float(blend["bias"][k]) if blend["used"][k] else "",
                           "floor, spreads": float(floor["rms"][k]) if blend["used"][k] else "",
                           "scored": "blend_rmse" if blend["seen"][k] else "hidden: blend_rmse_all only"
                           if blend["used"][k] else "not moved"} for k in range(len(blend["rms"]))],
                         title="each weight against the truth projected onto the basis (blend_rmse); the floor: what "
                               "an exact observer of the skin misses, with the tracker's prior where the skin does not "
                               "show the basis (blend_floor)")
    if offsets:
        def row(what: str, take: str, pose6: np.ndarray, b: np.ndarray) -> dict:
            return {"take": take, "offset": what, "translation, mm": float(np.linalg.norm(pose6[:3]) * 1000),
                    "x, y, z, mm": " ".join(f"{v * 1000:+.3f}" for v in pose6[:3]),
                    "rotation, deg": float(np.degrees(np.linalg.norm(pose6[3:]))),
                    "weights, spreads RMS": float(np.sqrt(np.mean((b / model.spread) ** 2)))}

        rows = [row("the take's own", take, *offset) for take, offset in (own_offsets or {}).items()]
        taken = f"taken off ({p.landmark_level_share:g} of the {p.landmark_level}'s mean)"
        if p.landmark_level == "take":
            rows += [row(taken, take, *offset) for take, offset in offsets.items()]
        else:
            rows.append(row(taken, "all", *next(iter(offsets.values()))))
        ctx.report.table(rows, title="the full solve's mean offset from the landmark fits, in the model's frame (takes "
                         "that agree are one shift of the studio's), and the level taken off")
    residual = np.concatenate([tr.residual_px for tr, _ in takes.values()])
    ctx.report.table([{"camera": cam, "landmark RMS px": float(np.sqrt(np.nanmean(residual[:, c] ** 2)))}
                      for c, cam in enumerate(session.cameras)], title="landmark residual per camera")
    bad = [{"take": name, "frame": int(f), "rmse px": float(tr.rmse_px[f]), "iterations": int(tr.iterations[f])}
           for name, (tr, _) in takes.items() for f in np.flatnonzero(tr.tracked & ~tr.converged)]
    ctx.report.table(bad[:30] or [{"frames that did not converge": "none"}], title="frames that did not converge")
    untracked = [{"take": name, "frame": int(f), "interpolated": bool(tr.interpolated[f])}
                 for name, (tr, _) in takes.items() for f in np.flatnonzero(~tr.tracked)]
    if untracked:
        ctx.report.table(untracked[:50], title="untracked frames (too few confident landmarks)")
