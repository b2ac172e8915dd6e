"""`facestudio animate`: German text or a label sequence to a rendered clip, exports and an explanation.

Everything the user gave is checked before any model loads (empty text, a labels file that is not a list of
labels, a speed <= 0, an output folder that does not exist: one message, exit 2); the stages it needs must be
current in the store (else the message names the `facestudio run` to do); the clip and the exports are written
to temporary names and moved into place at the end, so a failure leaves nothing half written.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.errors import UserError


def _style(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"--style {text!r}: give two numbers, x,y (e.g. --style 0.5,-1)") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise UserError(f"--style {text!r}: the numbers must be finite")
    return x, y


def read_labels_file(path: Path) -> list[str]:
    """A labels file: a JSON list of label names, or plain text with one label per line (or comma-separated)."""
    if not path.is_file():
        raise UserError(f"{path}: no such labels file")
    text = path.read_text(encoding="utf-8").strip()
    if text.startswith("[") or text.startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UserError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, list) or not all(isinstance(v, str) and v.strip() for v in data):
            raise UserError(f"{path}: a labels file is a list of label names, e.g. [\"<idle>\", \"A\", \"P\"]")
        labels = [v.strip() for v in data]
    else:
        labels = [v.strip() for line in text.splitlines() for v in line.split(",") if v.strip()]
    if not labels:
        raise UserError(f"{path}: holds no labels")
    return labels


def _check_out(path: str | None, what: str) -> Path | None:
    if path is None:
        return None
    out = Path(path)
    if not out.parent.is_dir():
        raise UserError(f"{what} {out}: the folder {out.parent} does not exist")
    return out


def animate(args: argparse.Namespace) -> int:
    from pipeline.runner import Engine
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore
    from stages.capture.recording import write_video

    from .studio import Studio
    from .text import labels_of, words

    if args.speed <= 0 or not np.isfinite(args.speed):
        raise UserError(f"--speed {args.speed}: must be > 0 (1 is the recorded pace, 0.5 half as fast)")
    style = _style(args.style)
    out, export = _check_out(args.out, "--out"), _check_out(args.export, "--export")
    if out is not None and out.suffix.lower() != ".mp4":
        raise UserError(f"--out {out}: the clip is written as H.264 .mp4")
    if args.text is not None and not args.text.strip():
        raise UserError("--text is empty")
    labels_given = (args.labels.split(",") if args.labels is not None else
                    read_labels_file(Path(args.labels_file)) if args.labels_file is not None else None)
    if labels_given is not None:
        labels_given = [v.strip() for v in labels_given if v.strip()]
        if not labels_given:
            raise UserError("--labels holds no labels")
    dataset = load_dataset(Path(args.dataset))
    with Engine(dataset, ArtifactStore(Path(args.store))) as engine:
        keys = {s: engine.require_current_key(s) for s in Studio.NEEDS}
        folders = {s: engine.store.artifact_dir(s, key) for s, key in keys.items()}
    studio = Studio(folders)
    art = studio.animation
    spoken = []
    if args.text is not None:
        from stages.labels import load_label_table

        root = dataset.source_roots.get("label_table")
        if root is None:
            raise UserError(f"{dataset.path}: --text needs the label table (the source label_table: visemes.yaml)")
        table = load_label_table(root if root.is_file() else root / "visemes.yaml")
        spoken = words(args.text, table)
        labels = labels_of(spoken, art.rest_label)
    else:
        labels = labels_given
    art.label_ids(labels)  # an unknown label: the error lists the valid ones
    clip = studio.clip(labels, style, args.speed, args.turntable)
    if args.explain:
        _explain(spoken, labels, clip)
    timing = clip.frames.timing
    print(f"{clip.decoded.frames} frames ({clip.decoded.frames / clip.fps:.2f} s at {clip.fps:g} fps) from {len(labels)} "
          f"labels; synthesis {clip.fps_synthesis:.1f} fps (animation {clip.animation_seconds * 1000:.0f} ms, vae "
          f"{timing.decode * 1000:.0f} ms, paste {timing.paste * 1000:.0f} ms, mesh {timing.mesh * 1000:.0f} ms, render "
          f"{timing.render * 1000:.0f} ms); first frame after {clip.first_frame_s * 1000:.0f} ms")
    with tempfile.TemporaryDirectory(prefix=".animate-", dir=(out or export or Path.cwd()).parent) as tmp:
        staged = Path(tmp)
        if out is not None:
            write_video(staged / "clip.mp4", list(clip.frames.images), clip.fps)
        if export is not None:
            write_exports(staged / "export", studio, clip, keys, {"text": args.text, "labels": labels, "style": style,
                                                                   "speed": args.speed})
        if out is not None:
            (staged / "clip.mp4").replace(out)
            print(f"wrote {out}")
        if export is not None:
            if export.exists():
                shutil.rmtree(export)
            (staged / "export").replace(export)
            print(f"wrote {export}/ (parameters.json, parameters.csv, face.glb, textures/, manifest.json)")
    return 0


def _explain(spoken: list, labels: list[str], clip) -> None:
    durations = clip.decoded.durations()
    ms = 1000 / clip.fps
    if spoken:
        print("text -> phonemes (gruut, IPA) -> DISC -> visemes")
        for w in spoken:
            print(f"  {w.text:<16} {' '.join(w.phonemes):<28} {''.join(w.disc):<14} {' '.join(w.visemes)}")
    print("labels with the network's durations (frames, ms):")
    print("  " + "  ".join(f"{lab}:{d}({d * ms:.0f})" for lab, d in zip(labels, durations)))


def write_exports(folder: Path, studio, clip, keys: dict[str, str], request: dict) -> None:
    import cv2

    from stages.image_io import write_image

    from .exports import parameter_rows, write_glb, write_parameters
    from .synthesize import paste

    folder.mkdir(parents=True)
    write_parameters(folder, parameter_rows(clip.frame_labels, clip.frames.weights, clip.poses, clip.latents, clip.fps))
    ok, png = cv2.imencode(".png", cv2.cvtColor((np.clip(studio.base_texture, 0, 1) * 255 + 0.5).astype(np.uint8),
                                                cv2.COLOR_RGB2BGR))
    face = studio.face
    write_glb(folder / "face.glb", face.x0, face.basis, face.faces, face.uvs, png.tobytes(), clip.frames.weights,
              clip.poses, studio.neutral_pose, clip.fps)
    (folder / "textures").mkdir()
    for k, roi_texture in enumerate(clip.frames.roi_textures):
        texture = paste(studio.base_texture, roi_texture, face.roi)
        write_image(str(folder / "textures" / f"{k:06d}.png"),
                    cv2.cvtColor((np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
    (folder / "manifest.json").write_text(json.dumps({
        "request": request, "frames": clip.decoded.frames, "fps": clip.fps,
        "models": {stage: {"key": key, "folder": str(studio.folders[stage])} for stage, key in keys.items()},
        "files": {"parameters": ["parameters.json", "parameters.csv"], "glb": "face.glb",
                  "textures": f"textures/000000.png .. {clip.decoded.frames - 1:06d}.png"},
        "conventions": "pose6 = (t metres, axis-angle radians) T_world_face in calibrate's world; the .glb's node "
                       "pose is relative to the neutral pose; weights are facemodel's PCA weights (docs/conventions.md)"},
        indent=1))


def add_commands(sub: argparse._SubParsersAction) -> dict[str, Callable[[argparse.Namespace], int]]:
    p = sub.add_parser("animate", help="German text or labels to a rendered clip of the actor, with exports")
    p.add_argument("--dataset", required=True)
    p.add_argument("--store", default=".facestudio")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--text", help="German text (numbers and abbreviations are spelled out)")
    source.add_argument("--labels", help="labels, comma-separated: <idle>,I,T,A,L,I,-,T,<idle>")
    source.add_argument("--labels-file", help="a JSON list of labels, or one label per line")
    p.add_argument("--style", help="the style vector x,y (default 0,0; the report's style grid shows -2..2)")
    p.add_argument("--speed", type=float, default=1.0, help="< 1 slower, > 1 faster (default 1)")
    p.add_argument("--turntable", type=float, default=0.0, metavar="DEG",
                   help="swing the camera around the face by this many degrees in all (default 0: the frontal camera)")
    p.add_argument("--out", help="the clip, an .mp4 at the recording's fps")
    p.add_argument("--export", metavar="DIR", help="per-frame parameters (JSON, CSV), face.glb, textures/, manifest.json")
    p.add_argument("--explain", action="store_true", help="print text -> phonemes -> visemes with durations")
    return {"animate": animate}
