"""landmarks: 68 points in every camera of every frame, checked against each other by triangulation.

A fan-out stage: items are the frames of each take (all cameras of one instant), cut into chunks
that are cached on their own, so a new take computes only its own chunks. Each chunk runs
multiview.locate_landmarks with the predictor that landmark_predictor chose (the actor's own, or
the pretrained model); its key follows that predictor's artifact, so a retrained predictor reruns
the chunks. run() joins the chunks into one file per take (artifact.py, read by LandmarksArtifact),
records the metrics and draws the report. With a synthetic recording's ground truth it scores the
frames that were not annotated for training: nme_io, and nme_io_pretrained for the pretrained model
on boxes from the same triangulated head.
"""

from __future__ import annotations

from pipeline.context import Item, StageContext


def items(ctx: StageContext) -> list[Item]:
    """One item per frame of each take; its digest covers that frame's image in every camera."""
    from pipeline.hashing import digest_parts

    by_frame: dict[tuple[str, int], list[str]] = {}
    for rel, digest in sorted(ctx.inputs["capture"].files.items()):
        parts = rel.split("/")
        if len(parts) == 4 and parts[0] == "frames":
            by_frame.setdefault((parts[1], int(parts[3].split(".")[0])), []).append(f"{parts[2]}={digest}")
    return [Item(f"{take}/{frame:06d}", digest_parts(cams)[:20]) for (take, frame), cams in sorted(by_frame.items())]


def run_chunk(ctx: StageContext, chunk: list[Item]) -> None:
    import time

    import cv2
    import numpy as np

    from calibration.exports import read_cameras_json
    from pipeline.errors import UserError
    from stages.capture.session import Session
    from stages.ground_truth import ground_truth
    from stages.landmark_predictor.ert import FaceDetector, Predictor
    from stages.landmark_predictor.model import TrainedPredictor

    from .multiview import box_offsets, locate_landmarks
    from .params import LandmarksParams
    from .scoring import score_against_truth

    p = LandmarksParams.model_validate(ctx.params)
    capture = ctx.inputs["capture"]
    session = Session.load(capture.path)
    cameras = read_cameras_json(ctx.inputs["calibrate"].file("cameras.json"), session.cameras)
    trained_dir = ctx.inputs["landmark_predictor"].path
    trained = TrainedPredictor.load(trained_dir)
    predictor = trained.predictor(trained_dir)
    pretrained = predictor if predictor.name == "pretrained" else Predictor.pretrained()
    take = chunk[0].group
    frames = [int(i.id.rsplit("/", 1)[1]) for i in chunk]

    gt = ground_truth(capture.path)
    # with ground truth the scoring reads every frame again: keep them decoded (a synthetic recording's small frames)
    decoded: dict[tuple[int, int], np.ndarray] = {}

    def image(t: int, c: int) -> np.ndarray:
        if (t, c) in decoded:
            return decoded[t, c]
        path = capture.file(f"frames/{take}/{session.cameras[c]}/{frames[t]:06d}.png")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{path}: cannot decode this frame")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if gt is not None:
            decoded[t, c] = rgb
        return rgb

    started = time.perf_counter()
    result = locate_landmarks(image, len(frames), cameras, predictor, pretrained, FaceDetector(p.upsample),
                              p.threshold_px, p.sigma_px, p.refine_passes, box_offsets(p.box_samples, p.box_jitter))
    seconds = time.perf_counter() - started
    arrays = {name: getattr(result, name) for name in result.__dataclass_fields__}
    ctx.metrics.update({"seconds": seconds, "camera_frames": len(frames) * len(cameras),
                        "predictor_calls": predictor.calls, "predictor_seconds": predictor.seconds})
    if gt is not None:
        truth = gt.take(take)["landmarks2d"][frames]
        annotated = set(trained.annotated)
        scored = np.array([[f"{take}/{c}/{f}" not in annotated for c in session.cameras] for f in frames])
        arrays.update(score_against_truth(result, truth, cameras, pretrained, image, scored))
    out = ctx.out_dir / take
    out.mkdir(parents=True)
    np.savez_compressed(out / f"{frames[0]:06d}.npz", frames=np.array(frames), **arrays)


def run(ctx: StageContext) -> None:
    from stages.capture.session import Session
    from stages.landmark_predictor.model import TrainedPredictor

    from .artifact import write_index, write_take
    from .params import LandmarksParams
    from .report import write_report
    from .scoring import chunk_arrays, stage_metrics

    p = LandmarksParams.model_validate(ctx.params)
    session = Session.load(ctx.inputs["capture"].path)
    trained = TrainedPredictor.load(ctx.inputs["landmark_predictor"].path)
    takes = chunk_arrays(ctx.chunks)
    for take, (result, _) in takes.items():
        write_take(ctx.out_dir, take, result)
    write_index(ctx.out_dir, list(session.cameras), {t: len(r.points) for t, (r, _) in takes.items()}, trained.kind)
    ctx.metrics.update(stage_metrics(ctx.chunks, takes))
    ctx.metrics["actor_predictor"] = int(trained.kind == "actor")
    write_report(ctx, session, takes, p)
