"""capture's session.json, typed: what `recording.ingest` writes and the stages after capture read.

    {"actor", "fps", "units", "source_units_scale", "cameras", "resolution", "board",
     "takes": {take: frame count}, "board_captures": {camera: [file name in calib/<camera>/]}}
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar


@dataclass(frozen=True)
class Session:
    """One ingested recording: its cameras, takes and board captures."""

    actor: str
    fps: float
    units: str  # of the artifact's lengths: always "m"
    source_units_scale: float  # metres per unit of the recording's session.yaml
    cameras: tuple[str, ...]
    resolution: tuple[int, int]  # width, height of every camera
    board: str  # the board SPEC (calibration.boards.parse_board)
    takes: dict[str, int]  # take -> frame count, in recording order
    board_captures: dict[str, tuple[str, ...]]  # camera -> its board capture files in calib/<camera>/

    FILE: ClassVar[str] = "session.json"

    @property
    def frames(self) -> int:
        """Frames per camera over every take."""
        return sum(self.takes.values())

    def to_json(self) -> dict[str, Any]:
        return {"actor": self.actor, "fps": self.fps, "units": self.units, "source_units_scale": self.source_units_scale,
                "cameras": list(self.cameras), "resolution": list(self.resolution), "board": self.board,
                "takes": dict(self.takes), "board_captures": {c: list(n) for c, n in self.board_captures.items()}}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Session:
        return cls(data["actor"], data["fps"], data["units"], data["source_units_scale"], tuple(data["cameras"]),
                   (int(data["resolution"][0]), int(data["resolution"][1])), data["board"], dict(data["takes"]),
                   {c: tuple(n) for c, n in data["board_captures"].items()})

    def save(self, folder: Path) -> Path:
        """Write `folder/session.json`; returns its path."""
        path = folder / self.FILE
        path.write_text(json.dumps(self.to_json(), indent=1))
        return path

    @classmethod
    def load(cls, path: Path) -> Session:
        """From a capture artifact folder or from its session.json."""
        path = Path(path)
        return cls.from_json(json.loads((path / cls.FILE if path.is_dir() else path).read_text()))
