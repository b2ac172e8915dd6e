"""Face boxes and 68-point predictors: dlib's HOG detector, ensembles of regression trees (Kazemi & Sullivan
2014), the pretrained model, actor-specific training, and the box conventions that tie boxes to points.

The pretrained model is `face-recognition-models`' shape_predictor_68_face_landmarks.dat, loaded from
the installed package (no download). It was trained on iBUG 300-W, whose licence excludes commercial
use: a studio shipping facestudio commercially trains its own (the actor predictor is such a model).

A predictor was trained on boxes of one convention and must be given boxes of the same: the pretrained
model on dlib's HOG boxes, the actor predictor on boxes made from its annotated points. `BoxConvention`
makes either kind of box from a set of 68 points, so a box can follow the face from frame to frame.
Pure functions on arrays (RGB uint8 images, points as (68, 2) float 0-based pixel coordinates).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

N_POINTS = 68
# the outer eye corners: the inter-ocular normaliser of nme_io (300-W's convention)
EYE_OUTER = (36, 45)
GROUPS = {"jaw": range(0, 17), "brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48),
          "mouth": range(48, 68)}


def pretrained_path() -> Path:
    """The pretrained 68-point model inside the face-recognition-models package."""
    import face_recognition_models

    return Path(face_recognition_models.pose_predictor_model_location())


@dataclass(frozen=True)
class BoxConvention:
    """A box (left, top, width, height) from 68 points: a square of side `scale` times the points' larger
    extent, centred on their bounding box's centre shifted by (dx, dy) times that extent."""

    scale: float = 1.1
    dx: float = 0.0
    dy: float = 0.0

    def box(self, points: np.ndarray) -> np.ndarray:
        """(..., 68, 2) points -> (..., 4) boxes; NaN points give NaN boxes."""
        lo, hi = points.min(axis=-2), points.max(axis=-2)
        extent = (hi - lo).max(axis=-1)
        centre = (lo + hi) / 2 + np.stack([self.dx * extent, self.dy * extent], axis=-1)
        side = self.scale * extent
        return np.concatenate([centre - side[..., None] / 2, np.stack([side, side], axis=-1)], axis=-1)

    @classmethod
    def fit(cls, boxes: np.ndarray, points: np.ndarray) -> BoxConvention:
        """The convention of given boxes (N, 4) around given points (N, 68, 2): medians, robust to a bad face."""
        lo, hi = points.min(axis=-2), points.max(axis=-2)
        extent = (hi - lo).max(axis=-1)
        centre = (lo + hi) / 2
        side = np.sqrt(boxes[:, 2] * boxes[:, 3])
        box_centre = boxes[:, :2] + boxes[:, 2:] / 2
        return cls(float(np.median(side / extent)), float(np.median((box_centre[:, 0] - centre[:, 0]) / extent)),
                   float(np.median((box_centre[:, 1] - centre[:, 1]) / extent)))


# dlib's HOG boxes around the pretrained model's points: BoxConvention.fit on 120 HOG faces of the tiny
# synthetic recording gave (1.12, 0.007, -0.108); a chunk refits it on its own HOG detections
HOG_CONVENTION = BoxConvention(scale=1.12, dx=0.0, dy=-0.11)


def _rectangle(box: np.ndarray):
    import dlib

    left, top, width, height = (float(v) for v in box)
    return dlib.rectangle(int(round(left)), int(round(top)), int(round(left + width)), int(round(top + height)))


def _points(shape) -> np.ndarray:
    return np.array([(p.x, p.y) for p in shape.parts()], dtype=np.float64)


@lru_cache(maxsize=1)
def _hog_detector():
    import dlib

    return dlib.get_frontal_face_detector()  # half a second to build: once per process


class FaceDetector:
    """dlib's HOG frontal face detector: boxes with scores, the best first."""

    def __init__(self, upsample: int = 1, one_face: bool = True):
        self._detector = _hog_detector()
        self.upsample = upsample
        self.one_face = one_face

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, 4) boxes (left, top, width, height) and (K,) scores, by descending score.

        one_face (a studio frame): the image as it is first, upsampled (up to `upsample` times) only
        where that finds nothing, since each upsampling quadruples the cost and only faces under some
        80 pixels need it. Otherwise (a photo of several faces, small ones among them): `upsample` at once."""
        for level in range(self.upsample + 1) if self.one_face else [self.upsample]:
            rects, scores, _ = self._detector.run(image, level, 0.0)
            if len(rects):
                break
        boxes = np.array([(r.left(), r.top(), r.width(), r.height()) for r in rects], dtype=np.float64).reshape(-1, 4)
        order = np.argsort(-np.asarray(scores, dtype=np.float64))
        return boxes[order], np.asarray(scores, dtype=np.float64)[order]


@lru_cache(maxsize=4)
def _shape_predictor(path: str, size: int, mtime_ns: int):
    """dlib's model in the file, read once per process and file version: the pretrained one is 100 MB and took a
    second to load in every chunk (45 s of the demo's landmarks); calls on it only read it."""
    import dlib

    return dlib.shape_predictor(path)


@dataclass
class Predictor:
    """A 68-point shape predictor with the box convention it was trained on; counts its calls and time."""

    model: object
    convention: BoxConvention
    name: str
    calls: int = field(default=0)
    seconds: float = field(default=0.0)

    @classmethod
    def load(cls, path: Path, convention: BoxConvention, name: str) -> Predictor:
        st = Path(path).stat()
        return cls(_shape_predictor(str(path), st.st_size, st.st_mtime_ns), convention, name)

    @classmethod
    def pretrained(cls) -> Predictor:
        return cls.load(pretrained_path(), HOG_CONVENTION, "pretrained")

    def predict(self, image: np.ndarray, box: np.ndarray) -> np.ndarray:
        """(68, 2) points in the box (left, top, width, height)."""
        started = time.perf_counter()
        shape = self.model(image, _rectangle(box))
        self.seconds += time.perf_counter() - started
        self.calls += 1
        return _points(shape)


def nme_io(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-point distances over the true outer-eye-corner distance: (..., 68, 2) x2 -> (..., 68)."""
    io = np.linalg.norm(truth[..., EYE_OUTER[0], :] - truth[..., EYE_OUTER[1], :], axis=-1)
    return np.linalg.norm(points - truth, axis=-1) / io[..., None]


@dataclass
class TrainingResult:
    model: object
    train_nme: float
    heldout_nme: float | None
    curve: list[dict]  # faces used -> train and held-out nme_io, for the learning curve
    seconds: float


def _training_options(options: dict, seed: int, threads: int):
    import dlib

    opts = dlib.shape_predictor_training_options()
    for name, value in options.items():
        setattr(opts, name, value)
    opts.random_seed = str(seed)
    opts.num_threads = threads
    opts.be_verbose = False
    return opts


def _train(images: list[np.ndarray], boxes: np.ndarray, points: np.ndarray, options: dict, seed: int, threads: int):
    import dlib

    objects = [[dlib.full_object_detection(_rectangle(b), [dlib.point(int(round(x)), int(round(y))) for x, y in p])]
               for b, p in zip(boxes, points)]
    return dlib.train_shape_predictor(images, objects, _training_options(options, seed, threads))


def _mean_nme(model, images: list[np.ndarray], boxes: np.ndarray, points: np.ndarray) -> float:
    predicted = np.stack([_points(model(img, _rectangle(b))) for img, b in zip(images, boxes)])
    return float(nme_io(predicted, points).mean())


def train_actor_predictor(images: list[np.ndarray], points: np.ndarray, heldout: np.ndarray, options: dict,
                          convention: BoxConvention, seed: int = 0, threads: int = 2,
                          curve_fractions: tuple[float, ...] = (0.25, 0.5, 1.0)) -> TrainingResult:
    """Train on the annotated faces not held out; measure on both; retrain the final model on all.

    images: one RGB image per face; points (N, 68, 2); heldout (N,) bool. The learning curve trains on
    growing subsets of the training faces, so a reviewer sees whether more annotation would pay.
    """
    started = time.perf_counter()
    boxes = convention.box(points)
    train = np.flatnonzero(~heldout)
    test = np.flatnonzero(heldout)
    rng = np.random.default_rng(seed)
    order = rng.permutation(train)
    curve = []
    train_nme, heldout_nme = float("nan"), None
    for fraction in curve_fractions:
        subset = np.sort(order[:max(2, int(round(fraction * len(order))))])
        chosen = [images[i] for i in subset]
        model = _train(chosen, boxes[subset], points[subset], options, seed, threads)
        row = {"faces": int(len(subset)), "train_nme": _mean_nme(model, chosen, boxes[subset], points[subset])}
        if len(test):
            row["heldout_nme"] = _mean_nme(model, [images[i] for i in test], boxes[test], points[test])
        curve.append(row)
        train_nme, heldout_nme = row["train_nme"], row.get("heldout_nme")
    final = _train(images, boxes, points, options, seed, threads) if len(test) else model
    return TrainingResult(final, train_nme, heldout_nme, curve, time.perf_counter() - started)
