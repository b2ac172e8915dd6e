"""`facestudio export-recording`: a synthetic recording written out in the studio layout."""

from __future__ import annotations

import argparse
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import yaml

from pipeline.errors import UserError


def export_recording(args: argparse.Namespace) -> int:
    from pipeline.runner import Engine
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore

    from . import RECORDING_FOLDERS, recording_path

    dataset = load_dataset(Path(args.dataset))
    with Engine(dataset, ArtifactStore(Path(args.store))) as engine:
        key = engine.require_current_key("capture")
    source = recording_path(engine.store.artifact_dir("capture", key))
    if not source.is_dir():
        raise UserError(f"{args.dataset}: capture ingested a real recording; only synthetic recordings can be exported")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not empty")
    shutil.copytree(source, out, dirs_exist_ok=True)
    for sub in RECORDING_FOLDERS:  # the artifact keeps them once, beside recording/
        if (source.parent / sub).is_dir():
            shutil.copytree(source.parent / sub, out / sub)
    spec = {"name": f"{dataset.name}-recording",
            "description": f"the synthetic recording of {dataset.name}, exported in the studio layout",
            "dag": os.path.relpath(dataset.dag.path, out.resolve()),
            "sources": {"recording": ".", "rig": "rig"},
            # the other stages keep the dataset's params (lens model, predictor, ...): the same recording, ingested
            "params": {**{k: v for k, v in dataset.spec.params.items() if k != "capture"}, "capture": {"mode": "recording"}}}
    (out / "dataset.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    print(f"wrote {out} and {out / 'dataset.yaml'}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> dict[str, Callable[[argparse.Namespace], int]]:
    p = sub.add_parser("export-recording", help="write a synthetic recording in the studio layout + DIR/dataset.yaml")
    p.add_argument("--dataset", required=True)
    p.add_argument("--store", default=".facestudio")
    p.add_argument("--out", required=True)
    return {"export-recording": export_recording}
