"""Track benchmarks on a synthetic preset (FACESTUDIO_BENCH_PRESET, default demo): frames per second of the
solve on 2 cores for landmarks-only and the full objective (E_img as the defaults set it, `full`, with each
other image_reference, `full-<reference>`, its neutral registration inside the time as in a chunk of the stage, and
without the last solve of b alone, `full-unrefined`),
against the camera count (6, 12 and 32: the studio preset's). The 32-camera case cycles the preset's cameras, so
the cost of 32 views is measured on real frames. FACESTUDIO_BENCH_STORE reuses a store that has the preset's stages up to
facemodel and landmarks (default: a fresh temporary one).

Knobs for a smoke test (environment): FACESTUDIO_BENCH_CAMERAS, the camera counts, a comma list (default
"6,12,32"), and FACESTUDIO_BENCH_TRACK_FRAMES, the frames solved per case (default 16, at most the first take's).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.benchmarks import Result, benchmark

REPO = Path(__file__).resolve().parents[2]
CAMERA_COUNTS = (6, 12, 32)
FRAMES = 16  # solved per case


def bench_cameras() -> list[int]:
    env = os.environ.get("FACESTUDIO_BENCH_CAMERAS")
    return [int(x) for x in env.split(",") if x.strip()] if env is not None else list(CAMERA_COUNTS)


@benchmark("track")
def track_benchmarks() -> list[Result]:
    from calibration.exports import read_cameras_json
    from pipeline.executors import make_executor
    from pipeline.runner import Engine
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.ground_truth import ground_truth
    from stages.landmarks.artifact import LandmarksArtifact

    from . import _grey_frame
    from .params import TrackParams
    from .photometric import model_samples
    from .scoring import score_track, take_truth
    from .solve import ImageTerm, Tracker

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    dataset = load_dataset(REPO / "datasets" / f"{preset}.yaml")
    p = TrackParams()
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="fs-bench-track-") as tmp:
        store = Path(os.environ.get("FACESTUDIO_BENCH_STORE", Path(tmp) / "store"))
        with Engine(dataset, ArtifactStore(store)) as engine:
            keys = {}
            for until in ("facemodel", "landmarks"):
                _, states = engine.run(until=until, executor=make_executor("local", 2, None))
                keys.update({s.stage: s.key for s in states})
            folder = {stage: engine.store.artifact_dir(stage, key) for stage, key in keys.items()}
            session = Session.load(folder["capture"])
            all_cameras = read_cameras_json(folder["calibrate"] / "cameras.json", session.cameras)
            model = FaceModel.load(folder["facemodel"] / "model.npz")
            spread = model.spread
            take = next(iter(session.takes))
            frames = np.arange(min(int(os.environ.get("FACESTUDIO_BENCH_TRACK_FRAMES", FRAMES)), session.takes[take]))
            lm = LandmarksArtifact.load(folder["landmarks"]).take(take)
            gray = [[_grey_frame(folder["capture"], take, cam, f) for cam in session.cameras] for f in frames]
            neutral_gray = [_grey_frame(folder["capture"], take, cam, p.neutral_frame) for cam in session.cameras]
            samples = model_samples(model, p.image_samples)
            truth = ground_truth(folder["capture"])
            # objective -> its track params (None: landmarks only): the full objective as the defaults set it, with
            # the other references, and without b_refine_weight's last solve of b alone
            objectives = {"landmarks": None, "full": p}
            objectives.update({f"full-{r}": p.model_copy(update={"image_reference": r})
                               for r in ("views", "neutral", "both") if r != p.image_reference})
            objectives["full-unrefined"] = p.model_copy(update={"b_refine_weight": 0.0})
            for count in bench_cameras():
                pick = np.arange(count) % len(all_cameras)
                cameras = [all_cameras[i] for i in pick]
                tracker = Tracker.from_params(cameras, model, p)
                landmarks_b = None
                for objective, params in objectives.items():
                    image = None
                    t0 = time.perf_counter()
                    if params is not None:
                        image = ImageTerm.from_params([[g[i] for i in pick] for g in gray], model.welded_faces, samples,
                                                      params)
                        if params.image_reference != "views":  # as each chunk of the stage does, inside the time
                            n = p.neutral_frame
                            _, image.neutral = tracker.register_neutral(lm.points[n][pick], lm.confidence[n][pick],
                                                                        lm.points3d[n], [neutral_gray[i] for i in pick],
                                                                        image)
                    track = tracker.track(lm.points[frames][:, pick], lm.confidence[frames][:, pick], lm.points3d[frames],
                                          image)
                    fps = len(frames) / (time.perf_counter() - t0)
                    details = {"frames": len(frames), "tracked": int(track.tracked.sum()), "take": take,
                               "cameras": f"{count}" + (f" (the preset's {len(all_cameras)}, cycled)"
                                                        if count > len(all_cameras) else "")}
                    if params is None:
                        landmarks_b = track.b
                    else:  # what E_img moved: the weights against landmarks alone's, in spreads
                        details["b_change_spreads"] = float(np.sqrt(np.nanmean(((track.b - landmarks_b) / spread) ** 2)))
                    if truth is not None and count <= len(all_cameras):
                        scores = score_track(take_truth(truth, folder["capture"] / "rig", take, frames, cameras, model),
                                             model, track)
                        details.update({k: float(np.sqrt(np.nanmean(scores[k] ** 2)))
                                        for k in ("vertex_rmse_mm", "rot_err_deg", "trans_err_mm")})
                    default = objective in ("landmarks", "full")  # the targets
                    target = "> 3 with 12 cameras (goal >= 10)" if count == 12 and default else None
                    results.append({"name": f"track.fps.{preset}.{objective}.cameras{count}", "value": fps, "unit": "fps",
                                    "target": target, "details": details})
    return results
