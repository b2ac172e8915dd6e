"""Annotation files as annotators deliver them: ELAN .eaf (pympi-ling), Praat TextGrid (praatio),
CSV/TSV and Audacity label tracks. Readers return tiers of timed segments in seconds; writers take
intervals in seconds (a segment [start, end) in frames is written as [start / fps, end / fps]).

Hostile or broken files are bounded: a file over `max_file_mb` (20 MB by default) is refused before it is
read, ELAN's unaligned time slots are interpolated in one vectorised pass, and text is decoded strictly (UTF-16,
UTF-8, or a whole file of Windows Latin-1) or refused naming the byte offset, never with replacement characters.
"""

from __future__ import annotations

import csv
import io
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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
    encoding: str | None = None  # how a text file was decoded (utf-8, utf-8-sig, utf-16, cp1252); None for XML

    def tier(self, name: str) -> Tier | None:
        """The tier of that name, ignoring case."""
        return next((t for t in self.tiers if t.name.lower() == name.lower()), None)


FORMATS = {".eaf": "eaf", ".textgrid": "textgrid", ".csv": "csv", ".tsv": "csv", ".txt": "audacity"}
DEFAULT_MAX_FILE_MB = 20.0  # per annotation file; the annotations param max_file_mb (MB = 10**6 bytes)


def read_annotations(path: Path, max_file_mb: float = DEFAULT_MAX_FILE_MB) -> AnnotationFile:
    """Read any supported annotation file; an unreadable one is a UserError naming it. A file larger than
    `max_file_mb` is refused before a byte of it is read (the parsers need many times a file's size in memory)."""
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise UserError(f"{path}: unknown annotation format (expected {', '.join(sorted(FORMATS))})")
    check_size(path, max_file_mb)
    try:
        return {"eaf": read_eaf, "textgrid": read_textgrid, "csv": read_csv, "audacity": read_audacity}[fmt](path)
    except UserError:
        raise
    except Exception as exc:  # the parsers raise many kinds of errors on malformed files
        raise UserError(f"{path}: cannot read as {fmt}: {type(exc).__name__}: {exc}") from None


def check_size(path: Path, max_file_mb: float) -> None:
    """A UserError naming the file, its size and the param where the file is larger than max_file_mb."""
    size = path.stat().st_size
    if size > max_file_mb * 1e6:
        raise UserError(f"{path}: {size / 1e6:.3g} MB ({size} bytes), more than the {max_file_mb:g} MB an annotation "
                        "file may have (the annotations param max_file_mb); raise max_file_mb if the file is genuine")


def _interpolated_slots(slots: dict[str, int | None]) -> dict[str, float]:
    """Times of ELAN time slots in seconds; slots without a value are interpolated between their
    aligned neighbours in time order, as ELAN places them (before the first aligned slot and after the last
    one, that slot's time). One vectorised pass: np.interp over the slots' positions in the time order."""
    if not slots:
        return {}
    values = np.array([np.nan if v is None else float(v) for v in slots.values()])
    known = np.flatnonzero(~np.isnan(values))
    if not len(known):
        raise ValueError("no time slot has a time value")
    times = np.interp(np.arange(len(values)), known, values[known]) / 1000.0
    return dict(zip(slots, times.tolist()))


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
    siblings: dict[tuple[str, str], list[str]] = {}
    for aid, (tier, parent, _, _) in ref_all.items():
        siblings.setdefault((tier, parent), []).append(aid)
    place: dict[str, tuple[int, int]] = {}  # annotation id -> (its place among its siblings, their number)
    for group in siblings.values():
        order = _chain(group, {a: ref_all[a][3] for a in group}) if len(group) > 1 else group
        place.update((a, (k, len(order))) for k, a in enumerate(order))

    def span(aid: str, depth: int = 0) -> tuple[float, float]:
        if aid in spans:
            return spans[aid]
        if depth > 50 or aid not in ref_all:
            raise UserError(f"{path}: annotation {aid} refers to an annotation that does not exist")
        start, end = span(ref_all[aid][1], depth + 1)
        k, n = place[aid]
        if n > 1:
            start, end = start + (end - start) * k / n, start + (end - start) * (k + 1) / n
        spans[aid] = (start, end)
        return spans[aid]

    for name, (aligned, refs, _, _) in eaf.tiers.items():
        segs = [Segment(*spans[aid], value) for aid, (_, _, value, _) in aligned.items()]
        segs += [Segment(*span(aid), value) for aid, (_, value, _, _) in refs.items()]
        tiers.append(Tier(name, "interval", sorted(segs, key=lambda s: (s.start, s.end))))
    return AnnotationFile(path, "eaf", tiers)


def _chain(ids: list[str], previous: dict[str, str | None]) -> list[str]:
    """Siblings ordered by their PREVIOUS_ANNOTATION links (document order where links are absent); linear."""
    members = set(ids)
    first = [a for a in ids if not previous.get(a) or previous[a] not in members]
    nxt = {previous[a]: a for a in ids if previous.get(a) in members}
    order: list[str] = []
    seen: set[str] = set()
    for head in first:
        while head is not None and head not in seen:
            order.append(head)
            seen.add(head)
            head = nxt.get(head)
    return order + [a for a in ids if a not in seen]


# A valid UTF-8 sequence of two to four bytes: a file with one and also bytes that are not UTF-8 mixes encodings.
_UTF8_MULTIBYTE = re.compile(rb"[\xc2-\xdf][\x80-\xbf]|\xe0[\xa0-\xbf][\x80-\xbf]|[\xe1-\xec\xee\xef][\x80-\xbf]{2}"
                             rb"|\xed[\x80-\x9f][\x80-\xbf]|\xf0[\x90-\xbf][\x80-\xbf]{2}|[\xf1-\xf3][\x80-\xbf]{3}"
                             rb"|\xf4[\x80-\x8f][\x80-\xbf]{2}")


def decode_text(raw: bytes, path: Path) -> tuple[str, str]:
    """The text of a file and the encoding it was decoded with; never a replacement character.

    UTF-16 by its BOM, or by NUL bytes (more than 20 in the first 200 bytes) without one; UTF-8 with or without
    a BOM; else, where no byte of the file is part of a UTF-8 sequence, Windows Latin-1 (cp1252: Latin-1's letters,
    and the quotes, dashes and euro sign where Latin-1 has control codes), which older Praat versions and other
    tools write. Anything else (a file mixing UTF-8 and other bytes, a byte cp1252 leaves undefined, broken
    UTF-16) is a UserError naming the file and the byte offset."""
    def refuse(encoding: str, offset: int, why: str) -> UserError:
        line = raw[:offset].count(b"\n") + 1
        return UserError(f"{path}: not valid {encoding} at byte {offset} (line {line}, byte {raw[offset:offset + 1]!r}): "
                         f"{why}; save the file as UTF-8")

    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        encoding, body, skip = ("utf-16-le" if raw[:1] == b"\xff" else "utf-16-be"), raw[2:], 2
    elif raw[:200].count(b"\x00") > 20:
        encoding, body, skip = ("utf-16-le" if raw[1:2] == b"\x00" else "utf-16-be"), raw, 0
    elif raw.startswith(b"\xef\xbb\xbf"):
        encoding, body, skip = "utf-8-sig", raw[3:], 3
    else:
        encoding, body, skip = "utf-8", raw, 0
    try:
        text = body.decode(encoding.replace("-sig", ""))
    except UnicodeDecodeError as exc:
        if encoding != "utf-8":  # a BOM or NUL bytes said which encoding: no second guess
            raise refuse(encoding, skip + exc.start, f"the file starts as {encoding}") from None
        mixed = _UTF8_MULTIBYTE.search(raw)
        if mixed is not None:
            raise refuse("utf-8", exc.start, f"the file also holds UTF-8 (at byte {mixed.start()}), so it is neither "
                                             "UTF-8 nor Latin-1") from None
        try:
            text, encoding = raw.decode("cp1252"), "cp1252"
        except UnicodeDecodeError as legacy:
            raise refuse("utf-8 or cp1252 (Windows Latin-1)", legacy.start,
                         "the byte is undefined in cp1252 and starts no UTF-8 sequence") from None
    return text.lstrip("\ufeff").replace("\r\n", "\n").replace("\r", "\n"), encoding


def _text(path: Path) -> tuple[str, str]:
    """Decoded text (decode_text), CRLF to LF, BOM removed, and its encoding."""
    return decode_text(path.read_bytes(), path)


def read_textgrid(path: Path) -> AnnotationFile:
    """Long and short text formats; praatio parses, after the text is normalised to UTF-8 and LF."""
    from praatio import textgrid

    text, encoding = _text(path)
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
    return AnnotationFile(path, "textgrid", tiers, duration=_declared_xmax(text, tg.maxTimestamp), encoding=encoding)


def _declared_xmax(text: str, fallback: float) -> float:
    """The end time the file declares (praatio widens it to cover intervals that run past it)."""
    long = re.search(r"^\s*xmax\s*=\s*([-+0-9.eE]+)", text, re.MULTILINE)
    if long:
        return float(long.group(1))
    numbers = re.findall(r"^\s*([-+0-9.eE]+)\s*$", text, re.MULTILINE)
    return float(numbers[1]) if len(numbers) > 1 else fallback


def read_csv(path: Path) -> AnnotationFile:
    """start, end, label [, tier] rows; comma, semicolon or tab separated; a header row is optional."""
    text, encoding = _text(path)
    lines = [ln for ln in text.split("\n") if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        return AnnotationFile(path, "csv", [], encoding=encoding)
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
    return AnnotationFile(path, "csv", list(tiers.values()), encoding=encoding)


def read_audacity(path: Path) -> AnnotationFile:
    """Audacity label tracks: `start<TAB>end<TAB>label`; extended tracks add `\\<TAB>f0<TAB>f1` lines."""
    tier = Tier(path.stem, "interval")
    text, encoding = _text(path)
    for n, line in enumerate(text.split("\n"), start=1):
        if not line.strip() or line.startswith("\\"):
            continue
        parts = line.split("\t")
        try:
            start, end = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            raise UserError(f"{path}:{n}: expected start<TAB>end<TAB>label, got {line!r}") from None
        tier.segments.append(Segment(start, end, parts[2].strip() if len(parts) > 2 else ""))
    return AnnotationFile(path, "audacity", [tier], encoding=encoding)
