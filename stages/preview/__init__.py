"""preview: a fixed script rendered after each training, so QA sees what the trained face does.

German texts (params `texts`, through gruut to visemes), an expression sequence in two styles, and a turntable;
each synthesised by the call `facestudio animate` makes (stages/synthesis/studio.py), through the calibrated
camera that faces the actor, and set beside the recorded frames of that camera where the text is a word the
recording holds. Artifact: clips/<name>.mp4 and clips.json (labels, frames, durations, timing per clip); the
report holds the clips, a contact sheet of each, and the synthesis speed. Metrics: `fps` (frames per second of
the whole synthesis, animation step to rendered frame), `first_frame_ms`.
"""

from __future__ import annotations

from pipeline.context import StageContext


def run(ctx: StageContext) -> None:
    import json

    import numpy as np

    from pipeline.errors import UserError
    from stages.annotations.artifact import LabelledTakes
    from stages.capture.recording import write_video
    from stages.labels import load_label_table
    from stages.synthesis.studio import Studio
    from stages.synthesis.synthesize import paste
    from stages.synthesis.text import labels_of, words

    from .params import PreviewParams
    from .report import recorded_frames, side_by_side, write_report
    from .viewer import clip_data, write_viewer

    p = PreviewParams.model_validate(ctx.params)
    studio = Studio({s: ctx.inputs[s].path for s in Studio.NEEDS})
    art = studio.animation
    labelled = LabelledTakes.load(ctx.inputs["annotations"].path)
    table = load_label_table(ctx.sources["label_table"].path("visemes.yaml"))
    try:
        art.label_ids(p.expression)
    except UserError as exc:
        raise UserError(f"preview params expression: {exc}") from None
    styles = p.styles
    if styles is None:  # the styles learned for recorded sequences of the expression, else two corners of the grid
        shown = [lab for lab in p.expression if lab != art.rest_label]
        learned = [tuple(art.styles[q.id]) for q in labelled.sequences if q.text in shown and q.id in art.styles]
        styles = learned[:2] if len(learned) >= 2 else [(-1.5, 0.0), (1.5, 0.0)]
    script = []
    for text in p.texts:
        spoken = words(text, table)
        script.append({"name": text, "labels": labels_of(spoken, art.rest_label), "style": None, "turntable": 0.0,
                       "text": text, "words": [w.text for w in spoken]})
    for style in styles:
        script.append({"name": f"{' '.join(p.expression)} style ({style[0]:+.2f}, {style[1]:+.2f})",
                       "labels": list(p.expression), "style": tuple(style), "turntable": 0.0})
    if p.texts and p.turntable_deg > 0:
        script.append({**script[0], "name": f"{p.texts[0]} turntable", "turntable": p.turntable_deg})
    clips_dir = ctx.out_dir / "clips"
    clips_dir.mkdir()
    rows, made = [], []
    progress = ctx.progress.start(len(script), "synthesise")
    frames_total, seconds_total, first = 0, 0.0, []
    for k, item in enumerate(script):
        clip = studio.clip(item["labels"], item["style"], 1.0, item["turntable"])
        recorded = recorded_frames(ctx.inputs["capture"].path, labelled, item.get("text"), studio.camera.id) \
            if not item["turntable"] else None
        video = side_by_side(clip.frames.images, recorded) if recorded is not None else clip.frames.images
        name = f"{k:02d}.mp4"
        write_video(clips_dir / name, list(video), clip.fps)
        t = clip.frames.timing
        frames_total += clip.decoded.frames
        seconds_total += clip.animation_seconds + t.total
        first.append(clip.first_frame_s)
        rows.append({"clip": name, "name": item["name"], "labels": item["labels"], "style": item["style"],
                     "frames": clip.decoded.frames, "durations": clip.decoded.durations(),
                     "recorded_beside": recorded is not None, "fps": clip.fps_synthesis,
                     "seconds": {"animation": clip.animation_seconds, "decode": t.decode, "paste": t.paste, "mesh": t.mesh,
                                 "render": t.render}})
        made.append((item, clip, recorded))
        progress.advance()
    (ctx.out_dir / "clips.json").write_text(json.dumps({"camera": studio.camera.id, "fps": art.fps, "clips": rows}, indent=1))
    ctx.metrics.update({"clips": len(rows), "frames": frames_total, "fps": frames_total / seconds_total,
                        "first_frame_ms": float(1000 * np.median(first)), "camera": studio.camera.id,
                        "recorded_beside": sum(r["recorded_beside"] for r in rows)})
    write_report(ctx, made, rows, p)
    take = next(iter(studio.track.takes))
    tracked = studio.track.take(take)
    shown = np.flatnonzero(tracked.tracked & studio.textures.labels(take).textured)[:p.viewer_frames]
    frame_labels = labelled.takes[take].labels if take in labelled.takes else np.full(tracked.b.shape[0], -1)
    viewer_clips = [clip_data(f"{take} (tracked)", art.fps, tracked.b[shown], tracked.pose[shown],
                              [studio.textures.texture(take, int(f)) for f in shown],
                              [art.labels[k] if k >= 0 else "" for k in frame_labels[shown]])]
    for item, clip, _ in made:
        if not item["turntable"]:
            n = p.viewer_frames
            viewer_clips.append(clip_data(item["name"], clip.fps, clip.frames.weights[:n], clip.poses[:n],
                                          [paste(studio.base_texture, t, studio.face.roi) for t in clip.frames.roi_textures[:n]],
                                          clip.frame_labels[:n]))
    centre, up, forward = studio.face_axes
    folder = ctx.report.page("viewer", f"The tracked, textured mesh of {take} and the preview clips: drag to orbit, "
                             "scroll to zoom, the slider picks a frame.", height=600)
    write_viewer(folder, studio.face.x0, studio.face.basis, studio.face.faces, studio.face.uvs, centre, up, forward,
                 viewer_clips)
