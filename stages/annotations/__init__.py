"""annotations: the annotators' label tracks as labelled sequences (visemes, expressions, style ids).

Reads the take annotation files from the recording's annotations/ (source `recording`), or, for a
synthetic recording, those the capture stage wrote (`capture:annotations/**`); the take list and
fps come from `capture:session.json`. Those files, the label table and the params are the whole
key: frames never enter it, so an annotation fix reruns this stage and its dependents only.
Only annotations/<take>.<ext> is read (one file per take; the `prefer` param ranks formats); every other
file under annotations/ is a warning and a line of the report, never read.
Artifact: sequences.json. The report holds the label timelines, the files not read and the diff against the
previous version.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.context import StageContext
from pipeline.errors import UserError

LAYOUT = "annotations/<take>.<ext>"


def _annotation_files(ctx: StageContext) -> tuple[dict[str, list[tuple[str, Path]]], list[str]]:
    """Each take's candidate files as (path relative to the recording, path), and a line for every other file
    under annotations/: only annotations/<take>.<ext>, directly in annotations/ and of a known format, is read,
    so an old copy in a subfolder (annotations/archive/<take>.eaf) never stands in for the current file."""
    from stages.annotation_files import FORMATS

    source = ctx.sources.get("recording")
    if source is not None and source.root is not None:
        found = [(rel, source.path(rel)) for rel in sorted(source.files)]
    else:
        folder = ctx.inputs["capture"].file("annotations")
        found = sorted((f"annotations/{p.relative_to(folder).as_posix()}", p) for p in folder.rglob("*") if p.is_file())
    by_take: dict[str, list[tuple[str, Path]]] = {}
    not_read: list[str] = []
    for rel, path in found:
        parts = rel.split("/")
        if len(parts) != 2 or parts[0] != "annotations":
            not_read.append(f"not read: {rel} (only {LAYOUT} is read)")
        elif path.suffix.lower() not in FORMATS:
            not_read.append(f"not read: {rel} (not an annotation format; only {LAYOUT} is read, <ext> one of "
                            f"{', '.join(sorted(FORMATS))})")
        else:
            by_take.setdefault(path.stem, []).append((rel, path))
    return by_take, not_read


def _with_viseme_tier(af, take: str, viseme_tier: str):
    """A file with one unnamed track (an Audacity label track, whose tier is named after the file, i.e. the take)
    read as the viseme tier."""
    from dataclasses import replace

    if len(af.tiers) == 1 and af.tiers[0].name == take and af.tier(viseme_tier) is None:
        return replace(af, tiers=[replace(af.tiers[0], name=viseme_tier)])
    return af


def run(ctx: StageContext) -> None:
    from stages.annotation_files import read_annotations
    from stages.capture.session import Session
    from stages.labels import load_label_table

    from .artifact import LabelledTakes, TakeLabels
    from .importer import Problem, TierSettings, build_sequences, check_file, diff_sequences
    from .params import AnnotationsParams
    from .report import write_report

    p = AnnotationsParams.model_validate(ctx.params)
    table = load_label_table(ctx.sources["label_table"].path("visemes.yaml"))
    session = Session.load(ctx.inputs["capture"].path)
    fps, takes = session.fps, session.takes
    settings = TierSettings(p.viseme_tier, p.expression_tier, p.word_tier, p.alphabet)
    files, not_read = _annotation_files(ctx)
    for line in not_read:
        ctx.log.warning("%s", line)
    # every problem of every file is listed at once (docs/stages/annotations.md), a file for no take among them
    problems: list[Problem | UserError] = [
        Problem(str(files[name][0][1]), "", None, f"no take {name!r} in this recording (takes: {', '.join(takes)})")
        for name in sorted(set(files) - set(takes))]
    rank = {ext.lower(): i for i, ext in enumerate(p.prefer)}

    def rank_of(path: Path) -> int:
        return rank.get(path.suffix.lower().lstrip("."), len(rank))

    out: dict[str, TakeLabels] = {}
    for take, frames in takes.items():
        candidates = sorted(files.get(take, []), key=lambda c: rank_of(c[1]))
        if not candidates:
            ctx.log.warning("take %s has no annotation file", take)
            continue
        (rel, path), others = candidates[0], candidates[1:]
        tied = [r for r, q in others if rank_of(q) == rank_of(path)]
        if tied:  # the stage never picks one of two files at random
            problems.append(Problem(str(path), "", None, f"take {take!r} has {len(tied) + 1} files that the annotations "
                                    f"param prefer does not rank apart ({', '.join([rel, *tied])}); remove all but one, "
                                    "or list their formats in prefer"))
            continue
        for other, q in others:
            line = (f"not read: {other} ({rel} is read for take {take}: the annotations param prefer ranks "
                    f"{path.suffix.lower().lstrip('.')} before {q.suffix.lower().lstrip('.')})")
            not_read.append(line)
            ctx.log.info("%s", line)
        try:
            af = _with_viseme_tier(read_annotations(path, p.max_file_mb), take, settings.viseme_tier)
        except UserError as exc:  # unreadable, too large, not decodable: listed with the other problems
            problems.append(exc)
            continue
        if af.tier(settings.viseme_tier) is None and af.tier(settings.expression_tier) is None:
            names = ", ".join(t.name for t in af.tiers) or "none"
            problems.append(Problem(str(af.path), "", None,
                                    f"no tier {settings.viseme_tier!r} or {settings.expression_tier!r} (tiers: {names}); "
                                    "name the right tiers in the annotations params viseme_tier / expression_tier"))
            continue
        found = check_file(af, table, [settings.viseme_tier, settings.expression_tier], settings.alphabet,
                           fps=fps, duration=frames / fps)
        problems += found
        if found:
            continue
        sequences, labels = build_sequences(take, af, table, settings, fps, frames)
        out[take] = TakeLabels(path.name, frames, labels, tuple(sequences))
        ctx.log.info("%s: %d sequences from %s%s", take, len(sequences), rel,
                     f" (decoded as {af.encoding})" if af.encoding not in (None, "utf-8", "utf-8-sig") else "")
    if problems:
        listing = "\n  ".join(str(x) for x in problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        raise UserError(f"{len(problems)} annotation problems:\n  {listing}{more}")
    result = LabelledTakes(fps, tuple(table.labels), out)
    result.save(ctx.out_dir)
    ctx.metrics.update({
        "sequences": len(result.sequences),
        "labels": sum(len(q.segments) for q in result.sequences),
        "frames_labelled": int(sum(np.count_nonzero(t.labels >= 0) for t in out.values())),
        "takes_annotated": len(out)})
    diff = None
    if ctx.previous is not None:
        diff = diff_sequences(LabelledTakes.load(ctx.previous.path).to_json(), result.to_json())
        ctx.metrics["changes_since_previous"] = len(diff)
    write_report(ctx, result.to_json(), table.labels, fps, diff, not_read)
