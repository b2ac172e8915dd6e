"""`facestudio import-annotations`: the readers and checks of the annotations stage, on files, before a run."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from pipeline.errors import UserError

DEFAULT_TABLE = Path(__file__).resolve().parents[2] / "datasets" / "visemes.yaml"


def import_annotations(args: argparse.Namespace) -> int:
    from stages.annotation_files import DEFAULT_MAX_FILE_MB, read_annotations
    from stages.labels import load_label_table

    from .importer import check_file, tiers_json

    table = load_label_table(Path(args.labels))
    report, total = [], 0
    max_file_mb = args.max_file_mb if args.max_file_mb is not None else DEFAULT_MAX_FILE_MB
    for name in args.files:
        path = Path(name)
        entry: dict = {"path": str(path), "format": None, "tiers": [], "errors": []}
        try:
            af = read_annotations(path, max_file_mb) if path.exists() else None
            if af is None:
                raise UserError(f"{path}: no such file")
            entry["format"] = af.format
            entry["tiers"] = tiers_json(af, table, args.alphabet)
            for wanted in args.tier:
                if af.tier(wanted) is None:
                    entry["errors"].append(f"{path}: no tier {wanted!r} (tiers: {', '.join(t.name for t in af.tiers) or 'none'})")
            entry["errors"] += [str(p) for p in check_file(af, table, args.tier, args.alphabet, fps=args.fps)]
        except UserError as exc:
            entry["errors"].append(str(exc))
        total += len(entry["errors"])
        report.append(entry)
    if args.json:
        sys.stdout.write(json.dumps({"files": report, "errors": total}, indent=1, ensure_ascii=False) + "\n")
    else:
        for entry in report:
            tiers = ", ".join(f"{t['name']} ({len(t['segments'])})" for t in entry["tiers"])
            print(f"{entry['path']}: {entry['format'] or '?'}: {tiers or 'no tiers'}")
            for err in entry["errors"]:
                print(f"  error: {err}")
    return 1 if total else 0


def add_commands(sub: argparse._SubParsersAction) -> dict[str, Callable[[argparse.Namespace], int]]:
    p = sub.add_parser("import-annotations", help="parse and validate annotation files (ELAN, TextGrid, CSV, Audacity)")
    p.add_argument("--tier", action="append", default=[], metavar="NAME",
                   help="a tier that must exist and hold known labels (repeatable; matched ignoring case)")
    p.add_argument("--fps", type=float, help="the take's frame rate: boundaries off its frame grid are reported")
    p.add_argument("--alphabet", choices=("disc", "sampa", "ipa"), default="disc", help="phoneme symbols of the label tiers")
    p.add_argument("--labels", default=str(DEFAULT_TABLE), help="the label table (default: datasets/visemes.yaml)")
    p.add_argument("--max-file-mb", type=float, metavar="MB",
                   help="refuse a larger file unread (default: the annotations stage's max_file_mb default, 20)")
    p.add_argument("--json", action="store_true", help="print every file's tiers, segments and errors as JSON")
    p.add_argument("files", nargs="+", metavar="FILE")
    return {"import-annotations": import_annotations}
