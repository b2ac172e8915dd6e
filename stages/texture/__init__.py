"""texture: dynamic textures by alpha-expansion over all frames of a take (the paper's Eq. 5).

A fan-out over takes (one chunk per take: the temporal term links a take's frames, windows bound its
memory). Each chunk labels every triangle of every tracked frame with a source camera (selection.py),
levels the seams and writes one UV texture per frame (synthesis.py, extract.py), and scores the held-out
camera on its first frames. run() gathers the chunks into the artifact (artifact.py, read by
TextureArtifact), records the metrics and draws the report (report.py).
"""

from __future__ import annotations

from pipeline.context import Item, StageContext


def items(ctx: StageContext) -> list[Item]:
    """One item per take; its digest covers the take's frames and its track."""
    from pipeline.hashing import digest_parts

    by_take: dict[str, list[str]] = {}
    for rel, digest in sorted(ctx.inputs["capture"].files.items()):
        parts = rel.split("/")
        if len(parts) == 4 and parts[0] == "frames":
            by_take.setdefault(parts[1], []).append(f"{rel}={digest}")
    for rel, digest in sorted(ctx.inputs["track"].files.items()):
        if rel.startswith("takes/") and rel.endswith(".npz"):
            by_take.setdefault(rel[len("takes/"):-len(".npz")], []).append(f"{rel}={digest}")
    return [Item(take, digest_parts(parts)[:20]) for take, parts in sorted(by_take.items())]


def run_chunk(ctx: StageContext, chunk: list[Item]) -> None:
    import json
    import resource
    import time

    import cv2
    import numpy as np

    from calibration.exports import read_cameras_json
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.ground_truth import ground_truth
    from stages.track.artifact import TrackArtifact

    from .artifact import write_texture
    from .extract import extract_take
    from .params import TextureParams
    from .synthesis import texel_map
    from .views import HeldoutRenderer, eye_texels, heldout_camera

    p = TextureParams.model_validate(ctx.params)
    capture = ctx.inputs["capture"]
    session = Session.load(capture.path)
    cameras = read_cameras_json(ctx.inputs["calibrate"].file("cameras.json"), session.cameras)
    model = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    texmap = texel_map(model.uvs, model.faces, p.size)
    eyes = eye_texels(model, p.size)
    renderer = HeldoutRenderer(model.faces, model.uvs, len(model.x0), p.size)
    truth = ground_truth(capture.path)
    for item in chunk:
        take = item.id
        track = TrackArtifact.load(ctx.inputs["track"].path).take(take)
        heldout = heldout_camera(cameras, track, p.heldout_camera) if p.eval_frames else None
        out = ctx.out_dir / take
        labels = np.full((len(track.pose), len(model.faces)), -1, np.int8)

        def images_at(t: int, take: str = take) -> list[np.ndarray | None]:
            frames = []
            for cam in session.cameras:
                bgr = cv2.imread(str(capture.path / "frames" / take / cam / f"{t:06d}.png"), cv2.IMREAD_COLOR)
                frames.append(None if bgr is None else bgr[:, :, ::-1].astype(np.float32) / 255.0)
            return frames

        def write(t: int, texture: np.ndarray, filled: np.ndarray, frame_labels: np.ndarray, out=out, labels=labels) -> None:
            write_texture(out / "textures" / f"{t:06d}", texture, p.format)
            labels[t] = frame_labels

        def progress(what: str, done: int, total: int, take: str = take) -> None:
            if ctx.progress.description != f"{take} {what}":
                ctx.progress.start(total, f"{take} {what}")
            ctx.progress.advance(done - ctx.progress.done)

        started = time.perf_counter()
        result = extract_take(cameras, model.x0, model.basis, model.welded_faces, texmap, track.pose, track.b, track.tracked,
                              images_at, p, write, heldout, renderer, eyes, progress)
        history = result.selection.history
        width = max((len(h) for h in history), default=0)
        padded = np.full((len(history), width), np.nan)
        for i, h in enumerate(history):
            padded[i, :len(h)] = h
        np.savez_compressed(out / "labels.npz", labels=labels, textured=track.tracked, gains=result.gains,
                            energy_history=padded)
        closure = truth.take(take)["eyes"][:, 0].tolist() if truth is not None and "eyes" in truth.take(take) else None
        summary = {"frames": int(track.tracked.sum()), "energy": result.selection.energy,
                   "seam_err_before": result.seam_err_before,
                   "seam_err": result.seam_err, "unfilled_frac": result.unfilled_frac, "truncated": result.selection.truncated,
                   "unseen": result.selection.unseen, "triangles": result.triangles,
                   "heldout": None if heldout is None else session.cameras[heldout], "evaluation": result.evaluation,
                   "eye_brightness": [None if not np.isfinite(v) else float(v) for v in result.eye_brightness],
                   "eye_closure": closure}
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        for method, (rendered, real, mask) in result.heldout_views.items():
            np.savez_compressed(out / f"heldout_{method}.npz", rendered=rendered.astype(np.float16),
                                real=real.astype(np.float16), mask=mask)
        # timings and memory go to the chunk's metadata, not into summary.json: content is the same on every run
        ctx.metrics.update({"seconds": time.perf_counter() - started, "frames": summary["frames"],
                            "phase_seconds": result.seconds,
                            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def run(ctx: StageContext) -> None:
    import json
    import os
    import shutil

    from stages.capture.session import Session

    from .artifact import write_index
    from .params import TextureParams
    from .report import write_report
    from .views import stage_metrics

    p = TextureParams.model_validate(ctx.params)
    session = Session.load(ctx.inputs["capture"].path)
    summaries = {}
    for chunk in ctx.chunks:
        take = chunk.items[0].id
        source = chunk.path / take
        target = ctx.out_dir / "textures" / take
        target.mkdir(parents=True)
        for f in sorted((source / "textures").iterdir()):
            try:
                os.link(f, target / f.name)  # the chunk's file, not a copy: the store is one file system
            except OSError:
                shutil.copy2(f, target / f.name)
        (ctx.out_dir / "labels").mkdir(exist_ok=True)
        shutil.copy2(source / "labels.npz", ctx.out_dir / "labels" / f"{take}.npz")
        m = chunk.metrics
        summaries[take] = {**json.loads((source / "summary.json").read_text()), "seconds": m["phase_seconds"],
                           "wall_seconds": m["seconds"], "peak_rss_mb": m["peak_rss_mb"]}
    heldout = next((s["heldout"] for s in summaries.values() if s["heldout"]), None)
    write_index(ctx.out_dir, p.size, p.format, list(session.cameras), heldout, {t: s["frames"] for t, s in summaries.items()})
    ctx.metrics.update(stage_metrics(summaries))
    write_report(ctx, session, summaries, p)
