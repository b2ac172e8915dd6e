"""The annotations artifact, sequences.json, and its reader `LabelledTakes` (the animation stage reads it).

    sequences.json  {fps, labels: [name by id], takes: {take: {file, frames, labels: (frames,) id or -1,
                     sequences: [{id, take, kind, text, start, end, segments: [[start, end, label id], ...]}]}}}

Frames are the take's frame indices, `end` one past the last; a segment's label id indexes `labels`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .importer import Sequence, sequence_json

FILE = "sequences.json"


@dataclass(frozen=True)
class TakeLabels:
    file: str  # the annotation file the take's labels came from
    frames: int
    labels: np.ndarray  # (frames,) int label id, -1 where nothing is annotated
    sequences: tuple[Sequence, ...]


@dataclass(frozen=True)
class LabelledTakes:
    """`LabelledTakes.load(folder).takes["speech01"].sequences`."""

    fps: float
    labels: tuple[str, ...]  # label names in id order
    takes: dict[str, TakeLabels]

    @classmethod
    def load(cls, folder: Path) -> LabelledTakes:
        data = json.loads((folder / FILE).read_text())
        takes = {name: TakeLabels(t["file"], int(t["frames"]), np.asarray(t["labels"], dtype=np.int64),
                                  tuple(Sequence(q["id"], q["take"], q["kind"], q["text"], int(q["start"]), int(q["end"]),
                                                 [tuple(int(v) for v in s) for s in q["segments"]])
                                        for q in t["sequences"]))
                 for name, t in data["takes"].items()}
        return cls(float(data["fps"]), tuple(data["labels"]), takes)

    @property
    def sequences(self) -> list[Sequence]:
        """Every sequence of every take, takes in their recorded order."""
        return [q for t in self.takes.values() for q in t.sequences]

    def to_json(self) -> dict:
        """The takes as sequences.json holds them (the report's diff compares these)."""
        return {name: {"file": t.file, "frames": t.frames, "labels": t.labels.tolist(),
                       "sequences": [sequence_json(q) for q in t.sequences]} for name, t in self.takes.items()}

    def save(self, folder: Path) -> None:
        (folder / FILE).write_text(json.dumps({"fps": self.fps, "labels": list(self.labels), "takes": self.to_json()},
                                              indent=1))
