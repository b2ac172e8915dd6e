"""The texture artifact, written by the stage and read downstream (roi, vae, preview) with TextureArtifact.

    texture.json                 {size, format, cameras, heldout_camera, takes: {take: frames}}
    textures/<take>/<frame>.png  8-bit RGB (or .exr: linear float RGB), row 0 = v 1, one per tracked frame
    labels/<take>.npz            labels (T, F) int8 camera per triangle (-1: none), textured (T,) bool,
                                 gains (C, 3), energy_history (windows, sweeps) NaN-padded
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

INDEX = "texture.json"


def write_texture(path: Path, texture: np.ndarray, fmt: str) -> Path:
    """A texture (S, S, 3) float in [0, 1] as 8-bit PNG or linear float OpenEXR; returns the path written."""
    path = path.with_suffix("." + fmt)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "exr":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"RGB": np.ascontiguousarray(texture, dtype=np.float32)}) as f:
            f.write(str(path))
    else:
        import cv2

        from stages.image_io import write_image

        write_image(str(path), cv2.cvtColor((np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
    return path


def read_texture(path: Path) -> np.ndarray:
    """(S, S, 3) float32 RGB in [0, 1] from a PNG or an OpenEXR texture."""
    if path.suffix == ".exr":
        import OpenEXR

        with OpenEXR.File(str(path)) as f:
            return np.asarray(f.channels()["RGB"].pixels, dtype=np.float32)
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(path)
    return bgr[:, :, ::-1].astype(np.float32) / 255.0


@dataclass(frozen=True)
class TakeLabels:
    labels: np.ndarray  # (T, F) int8
    textured: np.ndarray  # (T,) bool
    gains: np.ndarray  # (C, 3)
    energy_history: np.ndarray  # (windows, sweeps + 1)


@dataclass(frozen=True)
class TextureArtifact:
    folder: Path
    size: int
    format: str
    cameras: list[str]
    heldout_camera: str | None
    takes: dict[str, int]

    @classmethod
    def load(cls, folder: Path) -> TextureArtifact:
        index = json.loads((folder / INDEX).read_text())
        return cls(folder, int(index["size"]), index["format"], list(index["cameras"]), index.get("heldout_camera"),
                   dict(index["takes"]))

    def texture_path(self, take: str, frame: int) -> Path:
        return self.folder / "textures" / take / f"{frame:06d}.{self.format}"

    def texture(self, take: str, frame: int) -> np.ndarray:
        """Frame `frame` of `take` as (size, size, 3) float32 RGB; KeyError for an untextured frame."""
        path = self.texture_path(take, frame)
        if not path.is_file():
            raise KeyError(f"{take} frame {frame} has no texture (untracked)")
        return read_texture(path)

    def labels(self, take: str) -> TakeLabels:
        with np.load(self.folder / "labels" / f"{take}.npz") as d:
            return TakeLabels(d["labels"], d["textured"], d["gains"], d["energy_history"])


def write_index(folder: Path, size: int, fmt: str, cameras: list[str], heldout: str | None, takes: dict[str, int]) -> None:
    (folder / INDEX).write_text(json.dumps({"size": size, "format": fmt, "cameras": cameras, "heldout_camera": heldout,
                                            "takes": takes}, indent=1))
