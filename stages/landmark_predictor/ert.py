"""Face boxes and 68-point predictors: dlib's HOG detector, ensembles of regression trees (Kazemi & Sullivan
2014), the pretrained model, actor-specific training, and the box conventions that tie boxes to points.

The pretrained model is `face-recognition-models`' shape_predictor_68_face_landmarks.dat, loaded from
the installed package (no download). It was trained on iBUG 300-W, whose licence excludes commercial
use: a studio shipping facestudio commercially trains its own (the actor predictor is such a model).

A predictor was trained on boxes of one convention and must be given boxes of the same: the pretrained
model on dlib's HOG boxes, the actor predictor on boxes made from its annotated points. `BoxConvention`
makes either kind of box from a set of 68 points, so a box can follow the face from frame to frame.
dlib's predictors and its trainer hold points as whole pixels: a prediction comes back rounded, and an annotation
goes in rounded (0.41 px RMS each on the demo's 100-px faces, and the same rounding every frame while a point stands
still). The actor predictor is therefore trained and run on the box's neighbourhood `upscale` times finer
(`upscaled_crop`, bilinear), where a whole pixel is 1/upscale of the image's. The pretrained model runs on the
image as it is: it was trained there, and on 40-px faces a finer crop moves its points by a pixel or more.

Pure functions on arrays (RGB uint8 images, points as (68, 2) float 0-based pixel coordinates).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pipeline.context import Progress

N_POINTS = 68
# the outer eye corners: the inter-ocular normaliser of nme_io (300-W's convention)
EYE_OUTER = (36, 45)
UPSCALE = 4  # the actor predictor's crops are this many times finer than the image: points to 1/4 px
CROP_MARGIN = 0.15  # a crop reaches this fraction of the box's side beyond it (the trees sample a little outside)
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


def upscaled_crop(image: np.ndarray, box: np.ndarray, upscale: int) -> tuple[np.ndarray, np.ndarray]:
    """The box's neighbourhood of the image (CROP_MARGIN of its side around it, inside the image) in grey (the trees
    read intensities; a third of the pixels to resize), resized `upscale` times (bilinear), and its origin: a pixel
    position u of the crop is (u + 0.5) / upscale - 0.5 + origin in the image (cv2.resize's pixel-centre
    convention, exact for an integer factor). upscale 1: the image itself."""
    import cv2

    if upscale == 1:
        return image, np.zeros(2)
    height, width = image.shape[:2]
    left, top, w, h = (float(v) for v in box)
    pad = CROP_MARGIN * max(w, h)
    x0, y0 = max(0, int(np.floor(left - pad))), max(0, int(np.floor(top - pad)))
    x1, y1 = min(width, int(np.ceil(left + w + pad)) + 1), min(height, int(np.ceil(top + h + pad)) + 1)
    crop = image[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
    if crop.ndim == 3:
        crop = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
    return cv2.resize(crop, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_LINEAR), np.array([x0, y0], dtype=np.float64)


def to_crop(xy: np.ndarray, origin: np.ndarray, upscale: int) -> np.ndarray:
    """Image pixel positions (..., 2) -> positions in an `upscaled_crop` with that origin."""
    return (xy - origin + 0.5) * upscale - 0.5


def from_crop(uv: np.ndarray, origin: np.ndarray, upscale: int) -> np.ndarray:
    """Positions in an `upscaled_crop` (..., 2) -> image pixel positions."""
    return (uv + 0.5) / upscale - 0.5 + origin


def _crop_box(box: np.ndarray, origin: np.ndarray, upscale: int) -> np.ndarray:
    return np.concatenate([to_crop(np.asarray(box[:2], dtype=np.float64), origin, upscale),
                           np.asarray(box[2:], dtype=np.float64) * upscale])


def predict_points(model, image: np.ndarray, box: np.ndarray, upscale: int) -> np.ndarray:
    """(68, 2) points of a dlib shape predictor in the box (left, top, width, height), to 1/upscale px."""
    crop, origin = upscaled_crop(image, box, upscale)
    return from_crop(_points(model(crop, _rectangle(_crop_box(box, origin, upscale)))), origin, upscale)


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
    upscale: int = 1  # the scale the model was trained at, which it must run at
    calls: int = field(default=0)
    seconds: float = field(default=0.0)

    @classmethod
    def load(cls, path: Path, convention: BoxConvention, name: str, upscale: int = 1) -> Predictor:
        st = Path(path).stat()
        return cls(_shape_predictor(str(path), st.st_size, st.st_mtime_ns), convention, name, upscale)

    @classmethod
    def pretrained(cls) -> Predictor:
        return cls.load(pretrained_path(), HOG_CONVENTION, "pretrained")

    def predict(self, image: np.ndarray, box: np.ndarray) -> np.ndarray:
        """(68, 2) points in the box (left, top, width, height), to 1/upscale px."""
        started = time.perf_counter()
        points = predict_points(self.model, image, box, self.upscale)
        self.seconds += time.perf_counter() - started
        self.calls += 1
        return points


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


def _training_options(options: dict, seed: int):
    import dlib

    opts = dlib.shape_predictor_training_options()
    for name, value in options.items():
        setattr(opts, name, value)
    opts.random_seed = str(seed)
    opts.num_threads = 1  # dlib's threads slow its trainer here: trainings run side by side instead (train_actor_predictor)
    opts.be_verbose = False
    return opts


def _train(images: list[np.ndarray], boxes: np.ndarray, points: np.ndarray, options: dict, seed: int, upscale: int):
    """dlib's trainer on each face's upscaled crop, its points there (dlib rounds them to the crop's whole pixels)."""
    import dlib

    crops, objects = [], []
    for image, box, pts in zip(images, boxes, points):
        crop, origin = upscaled_crop(image, box, upscale)
        parts = np.rint(to_crop(pts, origin, upscale)).astype(int)
        crops.append(crop)
        objects.append([dlib.full_object_detection(_rectangle(_crop_box(box, origin, upscale)),
                                                   [dlib.point(int(x), int(y)) for x, y in parts])])
    return dlib.train_shape_predictor(crops, objects, _training_options(options, seed))


def _mean_nme(model, images: list[np.ndarray], boxes: np.ndarray, points: np.ndarray, upscale: int) -> float:
    predicted = np.stack([predict_points(model, img, b, upscale) for img, b in zip(images, boxes)])
    return float(nme_io(predicted, points).mean())


def _training_job(images: list[np.ndarray], boxes: np.ndarray, points: np.ndarray, options: dict, seed: int,
                  upscale: int, test: tuple[list[np.ndarray], np.ndarray, np.ndarray] | None,
                  score: bool) -> tuple[object, dict | None]:
    """One training (in a worker process or here): the model and, with `score`, its nme_io on its own faces and on
    `test` (images, boxes, points) where given."""
    model = _train(images, boxes, points, options, seed, upscale)
    row = None
    if score:
        row = {"faces": len(images), "train_nme": _mean_nme(model, images, boxes, points, upscale)}
        if test is not None:
            row["heldout_nme"] = _mean_nme(model, *test, upscale)
    return model, row


def train_actor_predictor(images: list[np.ndarray], points: np.ndarray, heldout: np.ndarray, options: dict,
                          convention: BoxConvention, seed: int = 0, workers: int = 2, upscale: int = UPSCALE,
                          curve_fractions: tuple[float, ...] = (0.25, 0.5, 1.0),
                          progress: Progress | None = None) -> TrainingResult:
    """Train on the annotated faces not held out; measure on both; retrain the final model on all.

    images: one RGB image per face; points (N, 68, 2); heldout (N,) bool. The learning curve trains on
    growing subsets of the training faces, so a reviewer sees whether more annotation would pay. The trainings
    are independent: `workers` of them run at a time, each in its own process on one dlib thread (on the demo one
    thread trained in 64 s what dlib's two took 86 s for, and two side by side took 85 s; a thread count changes the
    model's last bits, the worker count does not). progress: advanced as each training ends.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    started = time.perf_counter()
    boxes = convention.box(points)
    train = np.flatnonzero(~heldout)
    test = np.flatnonzero(heldout)
    order = np.random.default_rng(seed).permutation(train)
    test_set = ([images[i] for i in test], boxes[test], points[test]) if len(test) else None
    jobs = {}  # name -> the job's face ids and whether to score it; the largest first, so that the workers finish together
    if len(test):
        jobs["final"] = (np.arange(len(images)), False)
    for fraction in sorted(curve_fractions, reverse=True):
        jobs[fraction] = (np.sort(order[:max(2, int(round(fraction * len(order))))]), True)
    args = {name: ([images[i] for i in ids], boxes[ids], points[ids], options, seed, upscale, test_set, score)
            for name, (ids, score) in jobs.items()}
    if progress is not None:
        progress.start(len(jobs), "train the learning curve's predictors and the final one")
    results = {}
    if min(workers, len(jobs)) <= 1:
        for name, a in args.items():
            results[name] = _training_job(*a)
            if progress is not None:
                progress.advance()
    else:
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_training_job, *a): name for name, a in args.items()}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                if progress is not None:
                    progress.advance()
    curve = [results[fraction][1] for fraction in curve_fractions]
    last = results[curve_fractions[-1]]
    final = results["final"][0] if len(test) else last[0]
    return TrainingResult(final, last[1]["train_nme"], last[1].get("heldout_nme"), curve, time.perf_counter() - started)
