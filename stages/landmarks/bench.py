"""Landmark benchmarks on a synthetic preset (FACESTUDIO_BENCH_PRESET, default demo): the predictor alone
beside dlib's bare predictor call on the same boxes (the paper's "one millisecond" anchor), the whole
stage per camera-frame, and the stage with 1 and 2 worker processes.

Knobs (environment):
    FACESTUDIO_BENCH_PRESET             the synthetic preset (default demo)
    FACESTUDIO_BENCH_STORE              a store to reuse for the preset's stages up to landmark_predictor (default: a
                                        fresh temporary one); the stage runs force landmarks there, which remakes its
                                        artifact (the same files: the stage is deterministic)
    FACESTUDIO_BENCH_LANDMARKS_WORKERS  the worker counts of the stage runs, a comma list (default "1,2"; "2" for a
                                        smoke test: one stage run)
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.benchmarks import Result, benchmark

REPO = Path(__file__).resolve().parents[2]


@benchmark("landmarks")
def landmarks_benchmarks() -> list[Result]:
    import cv2
    import dlib

    from pipeline.executors import make_executor
    from pipeline.runner import Engine
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore
    from stages.capture.session import Session
    from stages.ground_truth import ground_truth
    from stages.landmark_predictor.model import TrainedPredictor

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    dataset = load_dataset(REPO / "datasets" / f"{preset}.yaml")
    results: list[Result] = []
    workers_list = [int(x) for x in os.environ.get("FACESTUDIO_BENCH_LANDMARKS_WORKERS", "1,2").split(",") if x.strip()]
    with tempfile.TemporaryDirectory(prefix="fs-bench-landmarks-") as tmp:
        store = Path(os.environ.get("FACESTUDIO_BENCH_STORE", Path(tmp) / "store"))
        with Engine(dataset, ArtifactStore(store)) as engine:
            _, states = engine.run(until="landmark_predictor", executor=make_executor("local", 2, None))
            keys = {s.stage: s.key for s in states}
            capture = engine.store.artifact_dir("capture", keys["capture"])
            trained_dir = engine.store.artifact_dir("landmark_predictor", keys["landmark_predictor"])
            session = Session.load(capture)
            take = next(iter(session.takes))
            truth = ground_truth(capture).take(take)["landmarks2d"]
            trained = TrainedPredictor.load(trained_dir)
            predictor = trained.predictor(trained_dir)
            frames = range(0, session.takes[take], 4)
            images = [np.ascontiguousarray(cv2.imread(str(capture / "frames" / take / cam / f"{f:06d}.png"))[:, :, ::-1])
                      for f in frames for cam in session.cameras]
            boxes = [predictor.convention.box(truth[f, c]) for f in frames for c in range(len(session.cameras))]
            rects = [dlib.rectangle(*(int(round(v)) for v in (b[0], b[1], b[0] + b[2], b[1] + b[3]))) for b in boxes]
            t0 = time.perf_counter()
            for img, rect in zip(images, rects):
                predictor.model(img, rect)
            bare_ms = 1000 * (time.perf_counter() - t0) / len(images)
            t0 = time.perf_counter()
            for img, box in zip(images, boxes):
                predictor.predict(img, box)
            ours_ms = 1000 * (time.perf_counter() - t0) / len(images)
            results += [
                {"name": f"landmarks.dlib_bare_ms_per_face.{preset}", "value": bare_ms, "unit": "ms",
                 "details": {"faces": len(images), "predictor": trained.kind}},
                {"name": f"landmarks.predictor_ms_per_face.{preset}", "value": ours_ms, "unit": "ms",
                 "target": f"<= {1.5 * bare_ms:.3g} (1.5 x dlib's bare call)",
                 "details": {"upscale": predictor.upscale,
                             "note": "Predictor.predict: the upscaled grey crop, the box conversion, the points to numpy"}},
            ]
            for workers in workers_list:
                t0 = time.perf_counter()
                _, states = engine.run(until="landmarks", force=["landmarks"], executor=make_executor("local", workers, None))
                seconds = time.perf_counter() - t0
                metrics = engine.store.manifest("landmarks", states[-1].key)["metrics"]
                per_frame = 1000 * seconds / metrics["camera_frames"]
                results.append({"name": f"landmarks.stage_ms_per_camera_frame.{preset}.workers{workers}", "value": per_frame,
                                "unit": "ms", "target": f"<= {1.5 * bare_ms:.3g} (1.5 x dlib's bare call)",
                                "details": {"camera_frames": metrics["camera_frames"], "seconds": seconds,
                                            "in_chunk_ms_per_camera_frame": metrics["ms_per_camera_frame"],
                                            "nme_io": metrics.get("nme_io"),
                                            "nme_io_pretrained": metrics.get("nme_io_pretrained"),
                                            "note": "wall time of the stage, ground-truth scoring included"}})
    return results
