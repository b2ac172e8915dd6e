"""What a stage sees: its inputs, params, sources, an output folder, a logger, progress, metrics, report.

A stage never opens the store or the catalog; the engine builds these objects for it.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .sources import SourceSet
from .store import MANIFEST, REPORT_DIR


@dataclass(frozen=True)
class Item:
    """One unit of fan-out work; `id` like 'take01/000042' (the part before the last '/' groups chunks)."""

    id: str
    digest: str

    @property
    def group(self) -> str:
        return self.id.rsplit("/", 1)[0] if "/" in self.id else ""


@dataclass
class InputArtifact:
    stage: str
    key: str
    digest: str
    path: Path
    _manifest: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def manifest(self) -> dict[str, Any]:
        if self._manifest is None:
            self._manifest = json.loads((self.path / MANIFEST).read_text())
        return self._manifest

    @property
    def metrics(self) -> dict[str, Any]:
        return self.manifest["metrics"]

    @property
    def files(self) -> dict[str, str]:
        """relative path -> sha256 of the artifact's files: item digests come from here for free."""
        return self.manifest["files"]

    def file(self, rel: str) -> Path:
        return self.path / rel


class Report:
    """A stage's report fragment: blocks of text, tables and images in `report/report.json`."""

    def __init__(self, out_dir: Path):
        self.dir = out_dir / REPORT_DIR
        self.blocks: list[dict[str, Any]] = []

    def text(self, markdown: str, title: str = "") -> None:
        self.blocks.append({"kind": "text", "title": title, "text": markdown})

    def table(self, rows: list[dict[str, Any]], title: str = "") -> None:
        self.blocks.append({"kind": "table", "title": title, "rows": rows})

    def image(self, name: str, source: Any, caption: str = "") -> Path:
        """Add an image: a matplotlib figure, or a file (copied unless it already is `report/name`)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        target = self.dir / name
        if hasattr(source, "savefig"):
            source.savefig(target, dpi=110, bbox_inches="tight", metadata={"Software": None} if name.endswith(".png") else None)
        elif Path(source).resolve() != target.resolve():
            shutil.copyfile(source, target)
        self.blocks.append({"kind": "image", "file": name, "caption": caption})
        return target

    def video(self, name: str, source: Path, caption: str = "") -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, self.dir / name)
        self.blocks.append({"kind": "video", "file": name, "caption": caption})

    def page(self, folder: str, caption: str = "", height: int = 560) -> Path:
        """Add an interactive page the stage writes itself: `report/<folder>/index.html` and what it loads, all
        relative and offline; the site copies the folder and shows the page in a frame. Returns the folder."""
        target = self.dir / folder
        target.mkdir(parents=True, exist_ok=True)
        self.blocks.append({"kind": "page", "file": folder, "caption": caption, "height": height})
        return target

    def save(self) -> None:
        if self.blocks:
            self.dir.mkdir(parents=True, exist_ok=True)
            (self.dir / "report.json").write_text(json.dumps({"blocks": self.blocks}, indent=1))


class Progress:
    """A progress handle for long work inside a stage; `advance()` after each unit."""

    def __init__(self, update: Callable[[str, int, int], None] | None = None):
        self._update = update
        self.total = 0
        self.done = 0
        self.description = ""

    def start(self, total: int, description: str) -> Progress:
        self.total, self.done, self.description = total, 0, description
        if self._update:
            self._update(description, 0, total)
        return self

    def advance(self, n: int = 1) -> None:
        self.done += n
        if self._update:
            self._update(self.description, self.done, self.total)


@dataclass
class ChunkResult:
    key: str
    items: list[Item]
    path: Path
    metrics: dict[str, Any]


def chunks_by_group(chunks: list[ChunkResult]) -> dict[str, list[ChunkResult]]:
    """A stage's chunks by their items' group (a take), each group's in item order (ids sort as they run)."""
    groups: dict[str, list[ChunkResult]] = {}
    for chunk in sorted(chunks, key=lambda c: c.items[0].id):
        groups.setdefault(chunk.items[0].group, []).append(chunk)
    return groups


@dataclass
class StageContext:
    stage: str
    params: dict[str, Any]
    inputs: dict[str, InputArtifact]
    sources: dict[str, SourceSet]
    out_dir: Path
    log: logging.Logger
    progress: Progress
    metrics: dict[str, Any] = field(default_factory=dict)
    report: Report | None = None
    chunks: list[ChunkResult] = field(default_factory=list)
    items: list[Item] = field(default_factory=list)
    previous: InputArtifact | None = None  # the version this stage had in the latest run before, for diffs
    # kept across failed and interrupted runs of this key (a long training's checkpoints), removed once it succeeds
    work_dir: Path | None = None

    def __post_init__(self) -> None:
        if self.report is None:
            self.report = Report(self.out_dir)
