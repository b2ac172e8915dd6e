"""The one accessor for a synthetic recording's ground truth; stages use it only to compute metrics.
Poses as in docs/conventions.md (calibration.poses converts)."""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import numpy as np

from calibration.camera import Camera


class GroundTruth:
    def __init__(self, folder: Path):
        self.folder = folder

    @cached_property
    def cameras(self) -> dict[str, Camera]:
        data = json.loads((self.folder / "cameras.json").read_text())
        return {c["id"]: Camera.from_json(c) for c in data["cameras"]}

    def take(self, name: str) -> dict[str, np.ndarray]:
        """weights (T, controls), pose (T, 6), landmarks3d (T, 68, 3), landmarks2d (T, cameras, 68, 2), labels (T,),
        eyes (T, 3): lid closure in [0, 1] and gaze x, y in metres (the painted eyes; a supplied rig's do not move).

        `pose` is the head's pose6 per frame: `T_from_pose6(pose[f])` is T_world_face, which takes the face
        rig's deformed vertices into the world (landmarks3d)."""
        with np.load(self.folder / f"{name}.npz") as data:
            return {k: data[k] for k in data.files}

    def labels(self, name: str) -> dict:
        return json.loads((self.folder / f"{name}.labels.json").read_text())

    @cached_property
    def T_world_board(self) -> list[np.ndarray]:
        """Per board capture (its number), the board-to-world 4x4."""
        return [np.array(T) for T in json.loads((self.folder / "board_poses.json").read_text())["poses"]]


def ground_truth(artifact_dir: Path) -> GroundTruth | None:
    """The ground truth a capture artifact carries, or None for a real recording."""
    folder = artifact_dir / "ground_truth"
    return GroundTruth(folder) if (folder / "cameras.json").exists() else None
