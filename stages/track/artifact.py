"""The track artifact: one npz per take and its reader (texture, vae and exports read it through this).

    takes/<take>.npz   pose (T, 6) pose6 of the model in calibrate's world, b (T, K), rmse_px (T,),
                       residual_px (T, C), iterations (T,), converged (T,), tracked (T,), interpolated (T,),
                       pose_landmarks (T, 6), b_landmarks (T, K): each frame's landmark fit, the full solve's start
                       (NaN where not solved; the level of pose and b comes from them, stages/track/level.py)
    track.json         cameras (axis C), components K, takes
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

INDEX = "track.json"


@dataclass
class TakeTrack:
    pose: np.ndarray
    b: np.ndarray
    rmse_px: np.ndarray
    residual_px: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    tracked: np.ndarray
    interpolated: np.ndarray
    pose_landmarks: np.ndarray
    b_landmarks: np.ndarray

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: Path) -> TakeTrack:
        with np.load(path) as data:
            return cls(**{f.name: data[f.name] for f in fields(cls)})

    def slice(self, frames: np.ndarray) -> TakeTrack:
        """The frames (indices into the take) of this track."""
        return TakeTrack(**{f.name: getattr(self, f.name)[frames] for f in fields(self)})

    @classmethod
    def concatenate(cls, parts: list[TakeTrack]) -> TakeTrack:
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})


@dataclass(frozen=True)
class TrackArtifact:
    """`TrackArtifact.load(folder).take("speech01").pose`."""

    folder: Path
    cameras: tuple[str, ...]
    components: int
    takes: dict[str, int]

    @classmethod
    def load(cls, folder: Path) -> TrackArtifact:
        index = json.loads((folder / INDEX).read_text())
        return cls(folder, tuple(index["cameras"]), index["components"], dict(index["takes"]))

    def take(self, name: str) -> TakeTrack:
        return TakeTrack.load(self.folder / "takes" / f"{name}.npz")


def write_index(folder: Path, cameras: list[str], components: int, takes: dict[str, int]) -> None:
    (folder / INDEX).write_text(json.dumps({"cameras": cameras, "components": components, "takes": takes}, indent=1))
