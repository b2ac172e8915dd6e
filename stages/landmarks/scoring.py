"""The landmarks stage's figures: per chunk against a synthetic recording's ground truth, and for the
whole stage from its chunks (timings, detection rate, reprojection, nme_io by camera and landmark group)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from calibration.camera import Camera
from pipeline.context import ChunkResult, chunks_by_group
from stages.landmark_predictor.ert import Predictor, nme_io

from .artifact import ARRAYS, concatenate
from .multiview import FrameLandmarks, boxes_from_projection, project_all

EXTRAS = ("frames", "nme_points", "nme_pretrained", "nme_triangulated", "scored")


def score_against_truth(result: FrameLandmarks, truth: np.ndarray, cameras: list[Camera], pretrained: Predictor,
                        image: Callable[[int, int], np.ndarray], scored: np.ndarray) -> dict[str, np.ndarray]:
    """Per camera-frame errors against the true points (T, C, 68, 2); scored (T, C): not annotated for training.

    The pretrained model is run on boxes of its own convention made from the triangulated head, the
    best boxes this pipeline can give it, so nme_io_pretrained measures the model, not its boxes."""
    T, C = result.points.shape[:2]
    sizes = [(cam.width, cam.height) for cam in cameras]
    pretrained_nme = np.full((T, C), np.nan)
    triangulated = np.full((T, C), np.nan)
    for t in range(T):
        projected = project_all(cameras, result.points3d[t])
        triangulated[t] = nanmean(nme_io(projected, truth[t]), axis=-1)
        boxes = boxes_from_projection(pretrained, projected, sizes)
        for c in np.flatnonzero(np.isfinite(boxes).all(axis=1)):
            pretrained_nme[t, c] = nme_io(pretrained.predict(image(t, c), boxes[c]), truth[t, c]).mean()
    return {"nme_points": nme_io(result.points, truth), "nme_pretrained": pretrained_nme,
            "nme_triangulated": triangulated, "scored": scored}


def read_chunk(path: Path) -> tuple[FrameLandmarks, dict[str, np.ndarray]]:
    with np.load(path) as data:
        return (FrameLandmarks(**{n: data[n] for n in ARRAYS}),
                {n: data[n] for n in EXTRAS if n in data.files})


def chunk_arrays(chunks: list[ChunkResult]) -> dict[str, tuple[FrameLandmarks, dict[str, np.ndarray]]]:
    """Each take's chunks joined in frame order: its landmarks and its extra (ground-truth) arrays."""
    out = {}
    for take, group in chunks_by_group(chunks).items():
        runs = [read_chunk(c.path / take / f"{c.items[0].id.rsplit('/', 1)[1]}.npz") for c in group]
        out[take] = (concatenate([r for r, _ in runs]), {n: np.concatenate([e[n] for _, e in runs]) for n in runs[0][1]})
    return out


def nanmean(values: np.ndarray, axis: int | None = None) -> np.ndarray:
    """np.nanmean without the warning for an all-NaN slice (an undetected face), which stays NaN."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(values, axis=axis)


def stage_metrics(chunks: list[ChunkResult], takes: dict[str, tuple[FrameLandmarks, dict]]) -> dict[str, float]:
    camera_frames = sum(c.metrics["camera_frames"] for c in chunks)
    calls = sum(c.metrics["predictor_calls"] for c in chunks)
    detected = sum(int(np.isfinite(r.points).all(axis=(2, 3)).sum()) for r, _ in takes.values())
    reprojection = np.concatenate([r.reprojection_px[r.inliers] for r, _ in takes.values()])
    metrics = {
        "camera_frames": camera_frames,
        "ms_per_camera_frame": 1000 * sum(c.metrics["seconds"] for c in chunks) / max(camera_frames, 1),
        "ms_per_face": 1000 * sum(c.metrics["predictor_seconds"] for c in chunks) / max(calls, 1),
        "detect_rate": detected / max(camera_frames, 1),
        "reprojection_px": float(np.median(reprojection)) if len(reprojection) else float("nan"),
        "triangulated_frac": float(np.mean(np.concatenate([np.isfinite(r.points3d).all(axis=-1).ravel()
                                                           for r, _ in takes.values()]))),
    }
    if all("nme_points" in e for _, e in takes.values()):
        scored = np.concatenate([e["scored"].ravel() for _, e in takes.values()])
        final = np.concatenate([e["nme_points"].mean(axis=-1).ravel() for _, e in takes.values()])
        pre = np.concatenate([e["nme_pretrained"].ravel() for _, e in takes.values()])
        tri = np.concatenate([e["nme_triangulated"].ravel() for _, e in takes.values()])
        both = scored & np.isfinite(final) & np.isfinite(pre)
        metrics.update({"scored_camera_frames": int(both.sum()), "nme_io": float(final[both].mean()),
                        "nme_io_pretrained": float(pre[both].mean()),
                        "nme_io_triangulated": float(nanmean(tri[both]))})
    return metrics


def nme_by_camera_and_group(takes: dict[str, tuple[FrameLandmarks, dict]], cameras: list[str],
                            groups: dict[str, range]) -> list[dict]:
    """Rows of the report's table: per camera, nme_io over its scored frames, per landmark group."""
    nme = np.concatenate([e["nme_points"] for _, e in takes.values()])  # (T, C, 68)
    scored = np.concatenate([e["scored"] for _, e in takes.values()])
    rows = []
    for c, name in enumerate(cameras):
        pts = nme[scored[:, c], c]
        rows.append({"camera": name, "all": float(nanmean(pts)),
                     **{g: float(nanmean(pts[:, list(idx)])) for g, idx in groups.items()}})
    return rows
