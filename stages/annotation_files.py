"""Annotation files as annotators deliver them: ELAN .eaf (pympi-ling), Praat TextGrid (praatio),
CSV/TSV and Audacity label tracks. Readers return tiers of timed segments in seconds; writers take
intervals in seconds (a segment [start, end) in frames is written as [start / fps, end / fps]).
"""

from __future__ import annotations

import csv
import io
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import UserError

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


@dataclass
class Segment:
    start: float  # seconds; a point tier's segments have start == end
    end: float
    label: str


@dataclass
class Tier:
    name: str
    kind: str  # interval | point
    segments: list[Segment] = field(default_factory=list)


@dataclass
class AnnotationFile:
    path: Path
    format: str
    tiers: list[Tier]
    duration: float | None = None  # the file's own end time where it states one

    def tier(self, name: str) -> Tier | None:
        """The tier of that name, ignoring case."""
        return next((t for t in self.tiers if t.name.lower() == name.lower()), None)


FORMATS = {".eaf": "eaf", ".textgrid": "textgrid", ".csv": "csv", ".tsv": "csv", ".txt": "audacity"}


def read_annotations(path: Path) -> AnnotationFile:
    """Read any supported annotation file; an unreadable one is a UserError naming it."""
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise UserError(f"{path}: unknown annotation format (expected {', '.join(sorted(FORMATS))})")
    try:
        return {"eaf": read_eaf, "textgrid": read_textgrid, "csv": read_csv, "audacity": read_audacity}[fmt](path)
    except UserError:
        raise
    except Exception as exc:  # the parsers raise many kinds of errors on malformed files
        raise UserError(f"{path}: cannot read as {fmt}: {type(exc).__name__}: {exc}") from None


def _interpolated_slots(slots: dict[str, int | None]) -> dict[str, float]:
    """Times of ELAN time slots in seconds; slots without a value are interpolated between their
    aligned neighbours in time order, as ELAN places them."""
    ids = list(slots)
    known = [(i, v) for i, v in enumerate(slots.values()) if v is not None]
    out: dict[str, float] = {}
    for i, sid in enumerate(ids):
        v = slots[sid]
        if v is not None:
            out[sid] = v / 1000.0
            continue
        before = [(j, t) for j, t in known if j < i]
        after = [(j, t) for j, t in known if j > i]
        if before and after:
            (j0, t0), (j1, t1) = before[-1], after[0]
            out[sid] = (t0 + (t1 - t0) * (i - j0) / (j1 - j0)) / 1000.0
        else:
            out[sid] = ((before or after)[-1 if before else 0][1]) / 1000.0
    return out


def read_eaf(path: Path) -> AnnotationFile:
    import pympi

    eaf = pympi.Elan.Eaf(str(path), suppress_version_warning=True)
    times = _interpolated_slots(eaf.timeslots)
    spans: dict[str, tuple[float, float]] = {}
    tiers = []
    for aligned, _, _, _ in eaf.tiers.values():
        for aid, (ts1, ts2, _value, _svg) in aligned.items():
            spans[aid] = (times[ts1], times[ts2])
    # Reference annotations take their parent's span; symbolic subdivisions split it in order.
    ref_all = {aid: (tier, ref, value, prev) for tier, (_, refs, _, _) in eaf.tiers.items()
               for aid, (ref, value, prev, _svg) in refs.items()}

    def span(aid: str, depth: int = 0) -> tuple[float, float]:
        if aid in spans:
            return spans[aid]
        if depth > 50 or aid not in ref_all:
            raise UserError(f"{path}: annotation {aid} refers to an annotation that does not exist")
        tier, parent, _, _ = ref_all[aid]
        start, end = span(parent, depth + 1)
        siblings = [a for a, (t, p, _, _) in ref_all.items() if t == tier and p == parent]
        if len(siblings) > 1:
            order = _chain(siblings, {a: ref_all[a][3] for a in siblings})
            k, n = order.index(aid), len(order)
            start, end = start + (end - start) * k / n, start + (end - start) * (k + 1) / n
        spans[aid] = (start, end)
        return spans[aid]

    for name, (aligned, refs, _, _) in eaf.tiers.items():
        segs = [Segment(*spans[aid], value) for aid, (_, _, value, _) in aligned.items()]
        segs += [Segment(*span(aid), value) for aid, (_, value, _, _) in refs.items()]
        tiers.append(Tier(name, "interval", sorted(segs, key=lambda s: (s.start, s.end))))
    return AnnotationFile(path, "eaf", tiers)


def _chain(ids: list[str], previous: dict[str, str | None]) -> list[str]:
    """Siblings ordered by their PREVIOUS_ANNOTATION links (document order where links are absent)."""
    first = [a for a in ids if not previous.get(a) or previous[a] not in ids]
    order, nxt = [], {previous[a]: a for a in ids if previous.get(a) in ids}
    for head in first:
        while head is not None and head not in order:
            order.append(head)
            head = nxt.get(head)
    return order + [a for a in ids if a not in order]


def _text(path: Path) -> str:
    """Decoded text: UTF-8 or UTF-16 by BOM (or by NUL bytes), CRLF to LF, BOM removed."""
    raw = path.read_bytes()
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        text = raw.decode("utf-16")
    elif raw[:200].count(b"\x00") > 20:
        text = raw.decode("utf-16-le" if raw[1:2] == b"\x00" else "utf-16-be")
    else:
        text = raw.decode("utf-8-sig", errors="replace")
    return text.lstrip("\ufeff").replace("\r\n", "\n").replace("\r", "\n")


def read_textgrid(path: Path) -> AnnotationFile:
    """Long and short text formats; praatio parses, after the text is normalised to UTF-8 and LF."""
    from praatio import textgrid

    text = _text(path)
    with tempfile.TemporaryDirectory() as tmp:
        clean = Path(tmp) / "clean.TextGrid"
        clean.write_text(text, encoding="utf-8")
        tg = textgrid.openTextgrid(str(clean), includeEmptyIntervals=False, reportingMode="silence",
                                     duplicateNamesMode="rename")
    tiers = []
    for name in tg.tierNames:
        tier = tg.getTier(name)
        if isinstance(tier, textgrid.IntervalTier):
            tiers.append(Tier(name, "interval", [Segment(e.start, e.end, e.label) for e in tier.entries]))
        else:
            tiers.append(Tier(name, "point", [Segment(e.time, e.time, e.label) for e in tier.entries]))
    return AnnotationFile(path, "textgrid", tiers, duration=_declared_xmax(text, tg.maxTimestamp))


def _declared_xmax(text: str, fallback: float) -> float:
    """The end time the file declares (praatio widens it to cover intervals that run past it)."""
    long = re.search(r"^\s*xmax\s*=\s*([-+0-9.eE]+)", text, re.MULTILINE)
    if long:
        return float(long.group(1))
    numbers = re.findall(r"^\s*([-+0-9.eE]+)\s*$", text, re.MULTILINE)
    return float(numbers[1]) if len(numbers) > 1 else fallback


def read_csv(path: Path) -> AnnotationFile:
    """start, end, label [, tier] rows; comma, semicolon or tab separated; a header row is optional."""
    text = _text(path)
    lines = [ln for ln in text.split("\n") if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        return AnnotationFile(path, "csv", [])
    dialect = csv.Sniffer().sniff(lines[0], delimiters=",;\t")
    rows = list(csv.reader(io.StringIO("\n".join(lines)), dialect))
    header = [c.strip().lower() for c in rows[0]]
    has_header = "start" in header and "end" in header
    if has_header:
        cols = {name: header.index(name) for name in ("start", "end", "label", "tier") if name in header}
        rows = rows[1:]
    else:
        cols = {"start": 0, "end": 1, "label": 2}
    tiers: dict[str, Tier] = {}
    for n, row in enumerate(rows, start=2 if has_header else 1):
        try:
            start, end = float(row[cols["start"]]), float(row[cols["end"]])
        except (ValueError, IndexError):
            raise UserError(f"{path}:{n}: a row needs numeric start and end seconds, got {row}") from None
        label = row[cols["label"]].strip() if cols.get("label", 99) < len(row) else ""
        tier = row[cols["tier"]].strip() if "tier" in cols and cols["tier"] < len(row) else path.stem
        tiers.setdefault(tier, Tier(tier, "interval")).segments.append(Segment(start, end, label))
    return AnnotationFile(path, "csv", list(tiers.values()))


def read_audacity(path: Path) -> AnnotationFile:
    """Audacity label tracks: `start<TAB>end<TAB>label`; extended tracks add `\\<TAB>f0<TAB>f1` lines."""
    tier = Tier(path.stem, "interval")
    for n, line in enumerate(_text(path).split("\n"), start=1):
        if not line.strip() or line.startswith("\\"):
            continue
        parts = line.split("\t")
        try:
            start, end = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            raise UserError(f"{path}:{n}: expected start<TAB>end<TAB>label, got {line!r}") from None
        tier.segments.append(Segment(start, end, parts[2].strip() if len(parts) > 2 else ""))
    return AnnotationFile(path, "audacity", [tier])
