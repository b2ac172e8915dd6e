"""capture: ingest a studio recording, or render the synthetic studio and ingest that.

Artifact:
    session.json                      fps, cameras, resolution, board, takes with frame counts
    frames/<take>/<camera>/<n>.png    the frame store (decoded once)
    calib/<camera>/<n>.png            board captures
    recording/                        synthetic only: session.yaml and takes/*.mp4 as the studio delivered them; the
                                      rest of its layout is not kept twice (export-recording puts it back from the
                                      folders above and below)
    rig/, annotations/, landmarks/    synthetic only: the actor rig, the annotators' files, the landmark clicks (ground truth)
    ground_truth/                     synthetic (or an exported synthetic recording) only; read via stages.ground_truth
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from pipeline.context import StageContext
from pipeline.errors import UserError


def run(ctx: StageContext) -> None:
    from stages.labels import load_label_table

    from .params import CaptureParams
    from .recording import ingest, validate_recording
    from .report import write_report

    p = CaptureParams.model_validate(ctx.params)
    started = time.perf_counter()
    if p.mode == "synthetic":
        from .synthetic import render_recording

        spec = p.synthetic
        assert spec is not None  # CaptureParams requires the recipe in synthetic mode
        table = load_label_table(ctx.sources["label_table"].path("visemes.yaml"))
        root = ctx.out_dir / "recording"
        ctx.log.info("rendering the synthetic studio into %s", root)
        progress = ctx.progress.start(1, "render")
        rig_source = ctx.sources.get("actor_rig")
        summary = render_recording(spec, table, root, p.seed,
                                   lambda what, done, total: _update(progress, done, total),
                                   rig_folder=rig_source.root if rig_source is not None else None)
        render_seconds = time.perf_counter() - started
        ctx.metrics["render_camera_frames_per_s"] = summary["camera_frames"] / render_seconds
    else:
        source = ctx.sources["recording"]
        if source.root is None:
            raise UserError("capture: mode is 'recording' but the dataset gives no `recording` source folder")
        root = source.root
        summary = None
        if (root / "ground_truth").is_dir():
            shutil.copytree(root / "ground_truth", ctx.out_dir / "ground_truth")
    recording = validate_recording(root)
    jobs = sum(len(t.videos) for t in recording.takes)
    progress = ctx.progress.start(jobs, "decode")
    t0 = time.perf_counter()
    session = ingest(recording, ctx.out_dir, workers=p.decode_workers, progress=progress.advance)
    decode_seconds = time.perf_counter() - t0
    if p.mode == "synthetic":
        from .synthetic import write_landmark_clicks

        ctx.metrics["landmark_clicks"] = write_landmark_clicks(root, ctx.out_dir / "frames", spec.landmark_clicks_fraction)
        _keep_once(root, ctx.out_dir)
    frames = sum(session["takes"].values())
    ctx.metrics.update({"cameras": len(session["cameras"]), "takes": len(session["takes"]), "frames": frames,
                        "camera_frames": frames * len(session["cameras"]),
                        "decode_camera_frames_per_s": frames * len(session["cameras"]) / decode_seconds,
                        "board_captures": max((len(v) for v in session["board_captures"].values()), default=0)})
    ctx.log.info("ingested %d takes, %d frames x %d cameras", len(session["takes"]), frames, len(session["cameras"]))
    write_report(ctx, session)


# What export-recording puts back beside recording/'s session.yaml and takes/: folders of the artifact that hold the
# same files (calib/ the same pixels, re-encoded at ingest). The demo kept 502 MB of board captures twice.
RECORDING_FOLDERS = ("calib", "rig", "annotations", "landmarks", "ground_truth")


def _keep_once(root: Path, out: Path) -> None:
    """Move the rendered recording's folders into the artifact, or drop them where ingest already wrote them."""
    for sub in RECORDING_FOLDERS:
        if not (root / sub).is_dir():
            continue
        if (out / sub).exists():
            shutil.rmtree(root / sub)
        else:
            (root / sub).rename(out / sub)


def _update(progress, done: int, total: int) -> None:
    if progress.total != total:
        progress.start(total, "render")
    progress.advance(done - progress.done)


def recording_path(artifact: Path) -> Path:
    """Where a synthetic capture artifact keeps the studio layout it ingested."""
    return artifact / "recording"
