"""track: head pose (pose6, model to calibrate's world) and the 15 PCA weights b of every frame.

A fan-out over the frames of each take, like landmarks; each chunk registers its first frame afresh
(rigid fit to the triangulated landmarks) and warm-starts the rest, so chunks are cached and computed
in any order. The objective is the paper's Eq. 4 (solve.py): landmarks, prior and E_img (photometric.py),
by default (`image_reference: both`) multi-view photometric consistency plus each camera against itself at
the take's neutral frame, which each chunk registers first; `views` or `neutral` keeps one of the two. run()
joins the chunks per take, takes the full solve's level from the landmark fits (level.py), writes the tracks
(artifact.py, read by TrackArtifact), records the metrics, draws the report. With a synthetic recording's ground
truth, run() scores pose, mesh and weights (scoring.py), before the level as well.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.context import Item, StageContext


def items(ctx: StageContext) -> list[Item]:
    from stages.landmarks import items as frame_items

    return frame_items(ctx)


def run_chunk(ctx: StageContext, chunk: list[Item]) -> None:
    import time

    import numpy as np

    from calibration.exports import read_cameras_json
    from pipeline.errors import UserError
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.landmarks.artifact import LandmarksArtifact

    from .params import TrackParams
    from .photometric import model_samples
    from .solve import ImageTerm, Tracker, triangulated_landmarks

    p = TrackParams.model_validate(ctx.params)
    capture = ctx.inputs["capture"]
    session = Session.load(capture.path)
    cameras = read_cameras_json(ctx.inputs["calibrate"].file("cameras.json"), session.cameras)
    model = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    tracker = Tracker.from_params(cameras, model, p)
    take = chunk[0].group
    frames = np.array([int(i.id.rsplit("/", 1)[1]) for i in chunk])
    lm = LandmarksArtifact.load(ctx.inputs["landmarks"].path).take(take)
    image = None
    started = time.perf_counter()
    if p.objective == "full":
        gray = [[_grey_frame(capture.path, take, cam, f) for cam in session.cameras] for f in frames]
        samples = model_samples(model, p.image_samples)
        image = ImageTerm.from_params(gray, model.welded_faces, samples, p)
        if p.image_reference in ("neutral", "both"):
            n = p.neutral_frame
            if n >= len(lm.points):
                raise UserError(f"track: neutral_frame {n} is past the end of take {take} ({len(lm.points)} frames)")
            found = triangulated_landmarks(lm.points3d[n])
            if found < p.min_landmarks:
                raise UserError(f"track: take {take}, neutral frame {n}: {found} triangulated landmarks, fewer than "
                                f"min_landmarks ({p.min_landmarks}); set track.neutral_frame to a frame whose face was "
                                "found, or image_reference: views")
            neutral_gray = [_grey_frame(capture.path, take, cam, n) for cam in session.cameras]
            _, image.neutral = tracker.register_neutral(lm.points[n], lm.confidence[n], lm.points3d[n], neutral_gray,
                                                        image)
    track = tracker.track(lm.points[frames], lm.confidence[frames], lm.points3d[frames], image)
    ctx.metrics.update({"seconds": time.perf_counter() - started, "frames": len(frames)})
    track.save(ctx.out_dir / take / f"{frames[0]:06d}.npz")


def _truth_rig(ctx: StageContext) -> Path:
    """The face rig the truth was rendered with: the dataset's (an exported recording), or capture's."""
    source = ctx.sources.get("rig")
    return source.root if source is not None and source.root is not None else ctx.inputs["capture"].file("rig")


def _grey_frame(capture: Path, take: str, camera: str, frame: int):
    """A camera-frame of the frame store as a grey image, or None where it is missing (E_img skips the camera)."""
    import cv2

    path = capture / "frames" / take / camera / f"{frame:06d}.png"
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None


def run(ctx: StageContext) -> None:
    import numpy as np

    from calibration.exports import read_cameras_json
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.ground_truth import ground_truth

    from .artifact import TakeTrack, write_index
    from .level import level_metrics, level_offset, level_tracks
    from .params import TrackParams
    from .report import write_report
    from .scoring import join_chunks, score_track, stage_metrics, surface_share, take_truth

    p = TrackParams.model_validate(ctx.params)
    session = Session.load(ctx.inputs["capture"].path)
    cameras = read_cameras_json(ctx.inputs["calibrate"].file("cameras.json"), session.cameras)
    model = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    solved = join_chunks(ctx.chunks)
    tracks, offsets = solved, {}
    if p.objective == "full" and p.landmark_level != "none":
        tracks, offsets = level_tracks(solved, p.landmark_level, p.landmark_level_share)
    for take, track in tracks.items():
        track.save(ctx.out_dir / "takes" / f"{take}.npz")
    write_index(ctx.out_dir, list(session.cameras), len(model.basis), {t: len(tr.pose) for t, tr in tracks.items()})
    gt = ground_truth(ctx.inputs["capture"].path)
    rig = _truth_rig(ctx)
    truths = {} if gt is None else {take: take_truth(gt, rig, take, np.arange(len(track.pose)), cameras, model)
                                    for take, track in solved.items()}

    def scored(group: dict[str, TakeTrack]) -> dict[str, tuple[TakeTrack, dict]]:
        return {take: (track, score_track(truths[take], model, track) if truths else {})
                for take, track in group.items()}

    takes = scored(tracks)
    surface = surface_share(rig, model)
    ctx.metrics.update(stage_metrics(ctx.chunks, takes, surface))
    if offsets:
        ctx.metrics.update(level_metrics(offsets, model.x0, model.basis))
        if gt is not None:  # what the level bought: the figures of the full solve as it was
            unleveled = stage_metrics(ctx.chunks, scored(solved), surface)
            ctx.metrics.update({f"unleveled_{k}": unleveled[k] for k in ("vertex_rmse_mm", "blend_rmse", "rot_err_deg",
                                                                          "trans_err_mm") if k in unleveled})
    own = {take: level_offset([track]) for take, track in solved.items()} if offsets else {}
    write_report(ctx, session, model, takes, p, surface, offsets, own)
