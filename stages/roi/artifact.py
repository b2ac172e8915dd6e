"""The roi artifact, the training set of the neural stages, read with RoiDataset.

    roi.json      {size, roi (u0, v0, u1, v1), texture_size, takes: {take: frames}, components}
    dataset.npz   textures (N, S, S, 3) uint8, weights (N, K) float32 (track's b), take (N,) str, frame (N,) int
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

INDEX = "roi.json"


@dataclass(frozen=True)
class RoiDataset:
    size: int
    roi: tuple[float, float, float, float]
    textures: np.ndarray  # (N, S, S, 3) uint8
    weights: np.ndarray  # (N, K) float32
    take: np.ndarray  # (N,) str
    frame: np.ndarray  # (N,) int

    @classmethod
    def load(cls, folder: Path) -> RoiDataset:
        index = json.loads((folder / INDEX).read_text())
        with np.load(folder / "dataset.npz") as d:
            return cls(int(index["size"]), tuple(index["roi"]), d["textures"], d["weights"], d["take"].astype(str), d["frame"])

    def save(self, folder: Path, texture_size: int) -> None:
        np.savez(folder / "dataset.npz", textures=self.textures, weights=self.weights, take=self.take, frame=self.frame)
        takes = {str(t): int((self.take == t).sum()) for t in dict.fromkeys(self.take.tolist())}
        (folder / INDEX).write_text(json.dumps({"size": self.size, "roi": list(self.roi), "texture_size": texture_size,
                                                "takes": takes, "components": int(self.weights.shape[1])}, indent=1))

    def textures_float(self) -> np.ndarray:
        return self.textures.astype(np.float32) / 255.0
