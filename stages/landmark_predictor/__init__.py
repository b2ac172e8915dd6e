"""landmark_predictor: the actor-specific 68-point predictor, trained on a few annotated frames of this actor.

The annotations come from the recording's landmarks/ folder (source `recording`: iBUG .pts beside each
image, or dlib XML), or, for a synthetic recording, from the ones the capture stage wrote
(`capture:landmarks/**`: ground truth standing in for a technician's clicks on at most 5 % of the
frames). Only those files enter the key, so a corrected annotation retrains the predictor and reruns
the landmarks chunks, and nothing upstream. With no annotations (`predictor: auto`) or `pretrained`,
the artifact names the pretrained model instead. Artifact: predictor.json (TrainedPredictor), actor.dat.
"""

from __future__ import annotations

from pipeline.context import StageContext


def run(ctx: StageContext) -> None:
    import cv2
    import numpy as np

    from pipeline.errors import UserError
    from stages.landmark_files import check_inside, read_annotation_folder

    from .ert import BoxConvention, train_actor_predictor
    from .model import ACTOR_FILE, TrainedPredictor, frame_id, heldout_split
    from .params import PredictorParams
    from .report import write_report

    p = PredictorParams.model_validate(ctx.params)
    source = ctx.sources.get("recording")
    if source is not None and source.root is not None and (source.root / "landmarks").is_dir():
        folder = source.root / "landmarks"
    else:
        folder = ctx.inputs["capture"].file("landmarks")
    annotations = read_annotation_folder(folder) if folder.is_dir() else []
    ctx.metrics["annotated_faces"] = len(annotations)
    too_few = len(annotations) < p.min_faces
    if p.predictor == "actor" and too_few:
        raise UserError(f"{folder}: {len(annotations)} annotated faces, fewer than min_faces = {p.min_faces}: too few "
                        "to train an actor predictor; annotate frames (iBUG .pts beside each image, or dlib XML) there")
    if p.predictor == "pretrained" or too_few:
        reason = ("the params ask for it" if p.predictor == "pretrained" else
                  f"no landmark annotations in {folder}" if not annotations else
                  f"{len(annotations)} annotated faces in {folder}, fewer than min_faces = {p.min_faces}")
        TrainedPredictor.pretrained(reason).save(ctx.out_dir)
        ctx.metrics["actor_predictor"] = 0
        ctx.report.text(f"The pretrained model is used: {reason}.", title="predictor")
        return
    progress = ctx.progress.start(len(annotations), "load annotated frames")
    images = []
    for a in annotations:
        bgr = cv2.imread(str(a.image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{a.image}: cannot decode the image that {a.source.name} annotates")
        check_inside(a, bgr.shape[1], bgr.shape[0])
        images.append(np.ascontiguousarray(bgr[:, :, ::-1]))
        progress.advance()
    points = np.stack([a.points for a in annotations])
    ids = [frame_id(folder, a.image) for a in annotations]
    heldout = heldout_split(ids, p.heldout_fraction, p.seed)
    convention = BoxConvention()
    result = train_actor_predictor(images, points, heldout, p.trainer.model_dump(), convention, p.seed, p.workers,
                                   p.upscale, progress=ctx.progress)
    result.model.save(str(ctx.out_dir / ACTOR_FILE))
    trained = TrainedPredictor("actor", "trained on this actor's annotated frames", convention,
                               [i for i in ids if i], [i for i, h in zip(ids, heldout) if i and h], result.curve,
                               p.trainer.model_dump(), result.train_nme, result.heldout_nme, len(annotations), p.upscale)
    trained.save(ctx.out_dir)
    ctx.metrics.update({"actor_predictor": 1, "train_nme_io": result.train_nme, "train_seconds": result.seconds,
                        "heldout_faces": int(heldout.sum())})
    if result.heldout_nme is not None:
        ctx.metrics["heldout_nme_io"] = result.heldout_nme
    ctx.log.info("actor predictor: %d faces, train nme %.4f, held-out %s, %.1f s", len(annotations), result.train_nme,
                 result.heldout_nme, result.seconds)
    write_report(ctx, trained, images, points, heldout)
