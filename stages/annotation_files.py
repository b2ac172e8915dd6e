"""Annotation files as annotators deliver them: ELAN .eaf (pympi-ling) and Praat TextGrid (praatio).

Times are seconds in the files; a segment [start, end) in frames is written as [start / fps, end / fps].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# ELAN stamps the file with the time it was written; a fixed stamp keeps synthetic recordings reproducible.
FIXED_DATE = "2026-01-01T00:00:00+00:00"


@dataclass(frozen=True)
class Interval:
    start: float  # seconds
    end: float
    label: str


def write_eaf(path: Path, tiers: dict[str, list[Interval]], media: str | None = None) -> None:
    import pympi

    eaf = pympi.Elan.Eaf(author="facestudio")
    eaf.adocument["DATE"] = FIXED_DATE
    eaf.remove_tier("default")
    if media:
        eaf.add_linked_file(media, mimetype="video/mp4")
    for name, intervals in tiers.items():
        eaf.add_tier(name)
        for iv in intervals:
            eaf.add_annotation(name, int(round(iv.start * 1000)), int(round(iv.end * 1000)), iv.label)
    eaf.to_file(str(path))


def write_textgrid(path: Path, tiers: dict[str, list[Interval]], duration: float) -> None:
    from praatio import textgrid

    tg = textgrid.Textgrid()
    for name, intervals in tiers.items():
        entries = [(iv.start, iv.end, iv.label) for iv in intervals]
        tg.addTier(textgrid.IntervalTier(name, entries, 0.0, duration))
    tg.save(str(path), format="long_textgrid", includeBlankSpaces=True)
