"""annotations: the annotators' label tracks as labelled sequences (visemes, expressions, style ids).

Reads the take annotation files from the recording's annotations/ (source `recording`), or, for a
synthetic recording, those the capture stage wrote (`capture:annotations/**`); the take list and
fps come from `capture:session.json`. Those files, the label table and the params are the whole
key: frames never enter it, so an annotation fix reruns this stage and its dependents only.
Artifact: sequences.json. The report holds the label timelines and the diff against the previous version.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.context import StageContext
from pipeline.errors import UserError


def _annotation_files(ctx: StageContext) -> dict[str, list[Path]]:
    source = ctx.sources.get("recording")
    if source is not None and source.root is not None:
        paths = [source.path(rel) for rel in source.files]
    else:
        paths = sorted(p for p in ctx.inputs["capture"].file("annotations").glob("*") if p.is_file())
    by_take: dict[str, list[Path]] = {}
    for p in paths:
        by_take.setdefault(p.stem, []).append(p)
    return by_take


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
    files = _annotation_files(ctx)
    # every problem of every file is listed at once (docs/stages/annotations.md), a file for no take among them
    problems = [Problem(str(files[name][0]), "", None, f"no take {name!r} in this recording (takes: {', '.join(takes)})")
                for name in sorted(set(files) - set(takes))]
    rank = {ext.lower(): i for i, ext in enumerate(p.prefer)}
    out: dict[str, TakeLabels] = {}
    for take, frames in takes.items():
        candidates = sorted(files.get(take, []), key=lambda f: rank.get(f.suffix.lower().lstrip("."), len(rank)))
        if not candidates:
            ctx.log.warning("take %s has no annotation file", take)
            continue
        af = _with_viseme_tier(read_annotations(candidates[0]), take, settings.viseme_tier)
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
        out[take] = TakeLabels(candidates[0].name, frames, labels, tuple(sequences))
        ctx.log.info("%s: %d sequences from %s", take, len(sequences), candidates[0].name)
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
    write_report(ctx, result.to_json(), table.labels, fps, diff)
