"""roi: every textured frame cropped to facemodel's texture-space ROI (the paper's Fig. 2) and resized, with
the frame's PCA weights from track: the one training set of the vae (artifact.py, read by RoiDataset)."""

from __future__ import annotations

from pipeline.context import StageContext


def run(ctx: StageContext) -> None:
    import numpy as np

    from pipeline.errors import UserError
    from stages.facemodel.model import FaceModel
    from stages.texture.artifact import TextureArtifact
    from stages.track.artifact import TrackArtifact

    from .artifact import RoiDataset
    from .crop import crop
    from .params import RoiParams
    from .report import write_report

    p = RoiParams.model_validate(ctx.params)
    model = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    textures = TextureArtifact.load(ctx.inputs["texture"].path)
    track = TrackArtifact.load(ctx.inputs["track"].path)
    crops, weights, takes, frames = [], [], [], []
    total = sum(textures.takes.values())
    progress = ctx.progress.start(total, "crop")
    for take in textures.takes:
        tt = track.take(take)
        for f in np.flatnonzero(textures.labels(take).textured):
            try:
                crops.append((crop(textures.texture(take, int(f)), model.roi, p.size) * 255 + 0.5).astype(np.uint8))
            except ValueError as exc:
                raise UserError(f"roi: {textures.texture_path(take, int(f))}: {exc}") from None
            weights.append(tt.b[f])
            takes.append(take)
            frames.append(int(f))
            progress.advance()
    if not crops:
        raise UserError("roi: the texture artifact has no textured frames")
    data = RoiDataset(p.size, model.roi, np.stack(crops), np.asarray(weights, np.float32), np.array(takes), np.array(frames))
    if not np.isfinite(data.weights).all():
        raise UserError("roi: track's weights hold NaN for a textured frame")
    data.save(ctx.out_dir, textures.size)
    u0, v0, u1, v1 = model.roi
    ctx.metrics.update({"frames": len(crops), "size": p.size, "takes": len(textures.takes),
                        "roi_texels": int(round((u1 - u0) * (v1 - v0) * textures.size**2))})
    write_report(ctx, data, textures, model, p)
