"""`facestudio landmarks-images` (68 points on ordinary photos) and `facestudio landmarks-export` (the least
confident camera-frames of a run, as images + iBUG .pts for a technician to correct)."""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.errors import UserError


def landmarks_images(args: argparse.Namespace) -> int:
    import cv2

    from stages.landmark_predictor.ert import BoxConvention, FaceDetector, Predictor
    from stages.landmark_predictor.model import INDEX, TrainedPredictor

    from .multiview import faces_in_image

    bootstrap = Predictor.pretrained()
    predictor = bootstrap
    if args.predictor:
        path = Path(args.predictor)
        if not path.is_file():
            raise UserError(f"{path}: no such predictor file")
        # an artifact's actor.dat runs with the box convention and the scale it was trained at (predictor.json beside it)
        trained = TrainedPredictor.load(path.parent) if (path.parent / INDEX).is_file() else None
        try:
            predictor = Predictor.load(path, trained.convention if trained else BoxConvention(), path.stem,
                                       trained.upscale if trained else args.upscale)
        except RuntimeError as exc:
            raise UserError(f"{path}: not a dlib shape predictor ({exc})") from None
    detector = FaceDetector(args.upsample, one_face=False)
    results = []
    for name in args.images:
        bgr = cv2.imread(name, cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{name}: cannot read this image (missing, or not an image OpenCV decodes)")
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        faces = faces_in_image(rgb, detector, predictor, bootstrap)
        results.append({"file": name, "width": rgb.shape[1], "height": rgb.shape[0],
                        "faces": [{"box": np.round(box, 2).tolist(), "score": round(score, 4),
                                   "points": np.round(points, 2).tolist()} for box, score, points in faces]})
        print(f"{name}: {len(faces)} face(s)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"predictor": predictor.name, "convention": "iBUG 68, 0-based pixel centres",
                               "images": results}, indent=1))
    print(f"wrote {out}")
    return 0


def landmarks_export(args: argparse.Namespace) -> int:
    from pipeline.runner import Engine
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore
    from stages.landmark_files import write_pts

    from .artifact import LandmarksArtifact
    from .report import least_confident

    dataset = load_dataset(Path(args.dataset))
    with Engine(dataset, ArtifactStore(Path(args.store))) as engine:
        landmarks_dir = engine.store.artifact_dir("landmarks", engine.require_current_key("landmarks"))
        capture_dir = engine.store.artifact_dir("capture", engine.require_current_key("capture"))
    artifact = LandmarksArtifact.load(landmarks_dir)
    takes = {t: (artifact.take(t), {}) for t in artifact.takes}
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not empty")
    listing = []
    for row in least_confident(takes, list(artifact.cameras), args.worst):
        take = takes[row["take"]][0]
        c = artifact.cameras.index(row["camera"])
        points = take.points[row["frame"], c]
        if not np.isfinite(points).all():
            continue  # no points to start from: the report lists the frame, a tool starts from scratch
        target = out / row["take"] / row["camera"] / f"{row['frame']:06d}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(capture_dir / "frames" / row["take"] / row["camera"] / target.name, target)
        write_pts(target.with_suffix(".pts"), points)
        listing.append({**row, "image": target.relative_to(out).as_posix()})
    (out / "worst.json").write_text(json.dumps(listing, indent=1))
    print(f"wrote {len(listing)} camera-frames to {out} (images + iBUG .pts, least confident first: worst.json).\n"
          f"Correct the points in any landmark tool, then copy the folders into the recording's landmarks/ "
          f"and run again: landmark_predictor retrains and the landmarks stage reruns.")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> dict[str, Callable[[argparse.Namespace], int]]:
    p = sub.add_parser("landmarks-images", help="68 landmarks on ordinary photos (HOG detector + ERT predictor)")
    p.add_argument("--out", required=True, help="JSON file: per image, each face's box, score and 68 points")
    p.add_argument("--predictor", help="a dlib .dat (e.g. a landmark_predictor artifact's actor.dat); default: pretrained")
    p.add_argument("--upscale", type=int, default=1,
                   help="the scale a --predictor without predictor.json beside it was trained at (default 1: whole pixels)")
    p.add_argument("--upsample", type=int, default=1,
                   help="times the detector upsamples each image (faces under 80 px need 1, under 40 px 2)")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    e = sub.add_parser("landmarks-export", help="the least confident camera-frames as images + .pts, to correct")
    e.add_argument("--dataset", required=True)
    e.add_argument("--store", default=".facestudio")
    e.add_argument("--worst", type=int, default=50, help="how many camera-frames")
    e.add_argument("--out", required=True)
    return {"landmarks-images": landmarks_images, "landmarks-export": landmarks_export}
