"""The landmarks artifact: one npz per take, and its reader (the tracker never parses it by hand).

    takes/<take>.npz   points (T, C, 68, 2), confidence (T, C, 68), boxes (T, C, 4), box_source (T, C),
                       points3d (T, 68, 3), reprojection_px (T, C, 68), inliers (T, C, 68)
    landmarks.json     cameras (the order of axis C), box source names, the predictor used, takes
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .multiview import BOX_SOURCES, FrameLandmarks

INDEX = "landmarks.json"


@dataclass
class TakeLandmarks(FrameLandmarks):
    """One take's landmarks, with the camera order of its axis C."""

    take: str = ""
    cameras: tuple[str, ...] = ()

    def box_source_name(self, t: int, c: int) -> str:
        return BOX_SOURCES[int(self.box_source[t, c])]

    @property
    def detected(self) -> np.ndarray:
        """(T, C) bool: the camera-frames that got 68 points."""
        return np.isfinite(self.points).all(axis=(2, 3))


ARRAYS = [f.name for f in fields(FrameLandmarks)]


def write_take(folder: Path, take: str, result: FrameLandmarks) -> Path:
    path = folder / "takes" / f"{take}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{name: getattr(result, name) for name in ARRAYS})
    return path


def concatenate(parts: list[FrameLandmarks]) -> FrameLandmarks:
    """Runs of frames of one take, in order, as one."""
    return FrameLandmarks(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in ARRAYS})


def read_run(path: Path) -> FrameLandmarks:
    with np.load(path) as data:
        return FrameLandmarks(**{name: data[name] for name in ARRAYS})


def write_index(folder: Path, cameras: list[str], takes: dict[str, int], predictor: str) -> None:
    (folder / INDEX).write_text(json.dumps({"cameras": cameras, "box_sources": list(BOX_SOURCES),
                                            "predictor": predictor, "takes": takes}, indent=1))


@dataclass(frozen=True)
class LandmarksArtifact:
    """Read a landmarks artifact: `LandmarksArtifact.load(folder).take("speech01").points`."""

    folder: Path
    cameras: tuple[str, ...]
    takes: dict[str, int]
    predictor: str

    @classmethod
    def load(cls, folder: Path) -> LandmarksArtifact:
        index = json.loads((folder / INDEX).read_text())
        return cls(folder, tuple(index["cameras"]), dict(index["takes"]), index["predictor"])

    def take(self, name: str) -> TakeLandmarks:
        run = read_run(self.folder / "takes" / f"{name}.npz")
        return TakeLandmarks(**{n: getattr(run, n) for n in ARRAYS}, take=name, cameras=self.cameras)
