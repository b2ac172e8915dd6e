"""The landmark_predictor artifact (predictor.json + actor.dat) and how annotated frames are named and split."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .ert import BoxConvention, Predictor

INDEX = "predictor.json"
ACTOR_FILE = "actor.dat"


def frame_id(folder: Path, image: Path) -> str | None:
    """'take/camera/frame' for an image at landmarks/<take>/<camera>/<frame>.png, else None (a photo
    that is not a frame of the recording: it trains, but there is no frame to leave out of the scores)."""
    try:
        parts = image.resolve().relative_to(folder.resolve()).with_suffix("").parts
    except ValueError:
        return None
    if len(parts) != 3 or not parts[2].isdigit():
        return None
    return f"{parts[0]}/{parts[1]}/{int(parts[2])}"


def heldout_split(ids: list[str | None], fraction: float, seed: int) -> np.ndarray:
    """(N,) bool: whole frames held out (every camera of an instant together, so no view of a held-out
    frame trains the model), a `fraction` of them drawn with the seed."""
    groups = [i.rsplit("/", 2)[0] + "/" + i.rsplit("/", 1)[1] if i else f"face{n}" for n, i in enumerate(ids)]
    unique = sorted(set(groups))
    rng = np.random.default_rng(seed)
    chosen = set(rng.choice(unique, size=int(round(fraction * len(unique))), replace=False).tolist()) if fraction else set()
    return np.array([g in chosen for g in groups], dtype=bool)


@dataclass
class TrainedPredictor:
    """What landmark_predictor decided: the actor model (with its training figures) or the pretrained one."""

    kind: str  # actor | pretrained
    reason: str
    convention: BoxConvention = field(default_factory=BoxConvention)
    annotated: list[str] = field(default_factory=list)  # 'take/camera/frame' of every annotated face
    heldout: list[str] = field(default_factory=list)
    curve: list[dict] = field(default_factory=list)
    options: dict = field(default_factory=dict)
    train_nme: float | None = None
    heldout_nme: float | None = None
    faces: int = 0
    upscale: int = 1  # the scale the actor model was trained at (an artifact from before the field: whole pixels)

    @classmethod
    def pretrained(cls, reason: str) -> TrainedPredictor:
        return cls("pretrained", reason)

    def save(self, folder: Path) -> None:
        data = asdict(self)
        data["convention"] = asdict(self.convention)
        (folder / INDEX).write_text(json.dumps(data, indent=1))

    @classmethod
    def load(cls, folder: Path) -> TrainedPredictor:
        data = json.loads((folder / INDEX).read_text())
        data["convention"] = BoxConvention(**data["convention"])
        return cls(**data)

    def predictor(self, folder: Path) -> Predictor:
        """The dlib model this artifact names (folder: the artifact's)."""
        if self.kind == "pretrained":
            return Predictor.pretrained()
        return Predictor.load(folder / ACTOR_FILE, self.convention, "actor", self.upscale)
