"""From annotation files to labelled sequences: label mapping, validation, frames, stable sequence ids.

Times become frames at the take's fps by rounding to the nearest frame boundary,
frame = floor(t * fps + 0.5); a segment [t0, t1) covers frames frame(t0) .. frame(t1) - 1.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from stages.annotation_files import AnnotationFile, Segment, Tier
from stages.labels import LabelTable

COMMON_FPS = (23.976, 24.0, 25.0, 29.97, 30.0, 48.0, 50.0, 59.94, 60.0, 100.0)


def frame_of(t: float, fps: float) -> int:
    return int(math.floor(t * fps + 0.5))


@dataclass(frozen=True)
class Problem:
    file: str
    tier: str
    time: float | None
    message: str

    def __str__(self) -> str:
        if not self.tier:  # a problem of the whole file
            return f"{self.file}: {self.message}"
        where = f"tier {self.tier!r}" + (f" at {self.time:.3f} s" if self.time is not None else "")
        return f"{self.file}: {where}: {self.message}"


@dataclass
class TierSettings:
    viseme_tier: str = "phonemes"
    expression_tier: str = "expressions"
    word_tier: str = "words"
    alphabet: str = "disc"


def tiers_json(af: AnnotationFile, table: LabelTable, alphabet: str) -> list[dict]:
    return [{"name": t.name, "kind": t.kind,
             "segments": [{"start": s.start, "end": s.end, "label": s.label,
                           "mapped": table.map_label(s.label, alphabet) if s.label.strip() else None} for s in t.segments]}
            for t in af.tiers]


def check_file(af: AnnotationFile, table: LabelTable, label_tiers: list[str], alphabet: str,
               fps: float | None = None, duration: float | None = None) -> list[Problem]:
    """Every problem in one file: negative durations, empty labels, overlaps, segments outside the take,
    unknown labels (in the label tiers, with the closest known label), times off the fps grid."""
    problems: list[Problem] = []
    name = str(af.path)
    duration = duration if duration is not None else af.duration
    wanted = {t.lower() for t in label_tiers}
    for tier in af.tiers:
        segs = tier.segments
        for s in segs:
            if s.end < s.start:
                problems.append(Problem(name, tier.name, s.start, f"negative duration: ends at {s.end:.3f} s, before it starts"))
            if tier.kind == "interval" and not s.label.strip() and af.format != "textgrid":
                problems.append(Problem(name, tier.name, s.start, "empty label"))
            if s.start < -1e-9 or (duration is not None and s.end > duration + 1e-6):
                limit = f"0 .. {duration:.3f} s" if duration is not None else "times >= 0"
                problems.append(Problem(name, tier.name, s.start,
                                        f"segment {s.start:.3f}-{s.end:.3f} s lies outside the take ({limit})"))
            if tier.name.lower() in wanted and s.label.strip() and table.map_label(s.label, alphabet) is None:
                hint = table.closest(s.label)
                problems.append(Problem(name, tier.name, s.start, f"unknown label {s.label!r}"
                                        + (f" (closest known label: {hint!r})" if hint else "")))
        ordered = sorted(segs, key=lambda s: s.start)
        for a, b in zip(ordered, ordered[1:]):
            if tier.kind == "interval" and b.start < a.end - 1e-6:
                problems.append(Problem(name, tier.name, b.start,
                                        f"overlaps the segment {a.label!r} ({a.start:.3f}-{a.end:.3f} s)"))
    if fps:
        problems += _fps_problems(af, fps, wanted)
    return problems


def _off_grid(times: np.ndarray, fps: float) -> float:
    x = times * fps
    return float(np.mean(np.abs(x - np.round(x)) > 0.1))


def _grid_error(times: np.ndarray, fps: float) -> float:
    x = times * fps
    return float(np.mean(np.abs(x - np.round(x))))


def _fps_problems(af: AnnotationFile, fps: float, wanted: set[str]) -> list[Problem]:
    times = np.array([t for tier in af.tiers if tier.name.lower() in wanted for s in tier.segments for t in (s.start, s.end)])
    times = times[times > 0]
    if len(times) < 4 or _off_grid(times, fps) <= 0.2:
        return []
    fits = sorted((_grid_error(times, f), f) for f in COMMON_FPS if _off_grid(times, f) <= 0.05)
    hint = f" (they fit {fits[0][1]:g} fps)" if fits else ""
    return [Problem(str(af.path), ",".join(sorted(wanted)), None,
                    f"{_off_grid(times, fps) * 100:.0f} % of the segment boundaries are off the {fps:g} fps frame grid{hint}: "
                    "an fps mismatch between the annotation and the take")]


@dataclass
class Sequence:
    id: str
    take: str
    kind: str  # speech | expression
    text: str
    start: int
    end: int
    segments: list[tuple[int, int, int]] = field(default_factory=list)  # (start, end, label id)


def _frames(seg: Segment, fps: float) -> tuple[int, int]:
    return frame_of(seg.start, fps), frame_of(seg.end, fps)


def _sequence_id(take: str, kind: str, t: float) -> str:
    """Stable: a sequence's id depends only on its own take, kind and start time, never on an index."""
    return f"{take}/{kind}/{int(round(t * 1000)):08d}"


def build_sequences(take: str, af: AnnotationFile, table: LabelTable, settings: TierSettings, fps: float,
                    frames: int) -> tuple[list[Sequence], np.ndarray]:
    """The take's sequences and its per-frame label ids (-1 where nothing is annotated)."""
    labels = np.full(frames, -1, dtype=np.int64)
    sequences: list[Sequence] = []
    visemes: Tier | None = af.tier(settings.viseme_tier)
    words: Tier | None = af.tier(settings.word_tier) if settings.word_tier else None
    expressions: Tier | None = af.tier(settings.expression_tier)
    if visemes is not None:
        segs = [s for s in visemes.segments if s.label.strip()]
        groups: list[tuple[str, float, list[Segment]]] = []
        if words is not None and words.segments:
            for w in words.segments:
                inside = [s for s in segs if s.start >= w.start - 1e-6 and s.end <= w.end + 1e-6]
                if inside:
                    groups.append((w.label, w.start, inside))
        else:
            for s in segs:
                if groups and abs(groups[-1][2][-1].end - s.start) < 0.5 / fps:
                    groups[-1][2].append(s)
                else:
                    groups.append(("", s.start, [s]))
        for text, t0, members in groups:
            parts = []
            for s in members:
                f0, f1 = _frames(s, fps)
                lid = table.label_id(table.map_label(s.label, settings.alphabet))
                labels[f0:f1] = lid
                parts.append((f0, f1, lid))
            sequences.append(Sequence(_sequence_id(take, "speech", t0), take, "speech",
                                      text or "".join(s.label for s in members), parts[0][0], parts[-1][1], parts))
    if expressions is not None:
        for s in expressions.segments:
            if not s.label.strip():
                continue
            f0, f1 = _frames(s, fps)
            lid = table.label_id(table.map_label(s.label, settings.alphabet))
            labels[f0:f1] = lid
            sequences.append(Sequence(_sequence_id(take, "expression", s.start), take, "expression",
                                      table.labels[lid], f0, f1, [(f0, f1, lid)]))
    return sorted(sequences, key=lambda q: q.start), labels


def sequence_json(q: Sequence) -> dict:
    return {**asdict(q), "segments": [list(p) for p in q.segments]}


def diff_sequences(previous: dict, current: dict) -> list[dict]:
    """Per take: segments added, removed, relabelled (same frames, other label) or retimed (same label,
    overlapping frames that differ)."""
    rows = []
    for take in sorted(set(previous) | set(current)):
        old = {tuple(s) for q in previous.get(take, {}).get("sequences", []) for s in q["segments"]}
        new = {tuple(s) for q in current.get(take, {}).get("sequences", []) for s in q["segments"]}
        gone, came = sorted(old - new), sorted(new - old)
        relabelled = [(a, b) for a in gone for b in came if a[:2] == b[:2]]
        retimed = [(a, b) for a in gone for b in came if a[2] == b[2] and a[0] < b[1] and b[0] < a[1] and a[:2] != b[:2]]
        paired_old = {a for a, _ in relabelled + retimed}
        paired_new = {b for _, b in relabelled + retimed}
        for kind, items in (("relabelled", relabelled), ("retimed", retimed)):
            rows += [{"take": take, "change": kind, "before": list(a), "after": list(b)} for a, b in items]
        rows += [{"take": take, "change": "removed", "before": list(a), "after": None} for a in gone if a not in paired_old]
        rows += [{"take": take, "change": "added", "before": None, "after": list(b)} for b in came if b not in paired_new]
    return rows
