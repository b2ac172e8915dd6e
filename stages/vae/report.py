"""The vae report: held-out reconstructions (input | output | error), the loss curves, an interpolation
between two expressions in latent space, samples from the prior, and a few held-out frames' decoded textures
pasted back into their frames' textures and rendered on the tracked mesh beside the recorded frame
(recorded | rendered | difference, PSNR over the face region)."""

from __future__ import annotations

import numpy as np

from pipeline.context import StageContext

BACKGROUND = (0.12, 0.12, 0.14)  # behind the rendered face (synthesis's)
CROP_MARGIN = 0.15  # of the face region's bounding box, around it in the figure


def write_report(ctx: StageContext, data, textures: np.ndarray, reconstructions: np.ndarray, heldout: np.ndarray,
                 mu: np.ndarray, vae, norm, result, p) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    held = np.flatnonzero(heldout)
    picks = held[np.linspace(0, len(held) - 1, min(p.samples, len(held))).astype(int)]
    fig, axes = plt.subplots(3, len(picks), figsize=(1.7 * len(picks), 5.2), squeeze=False)
    for i, k in enumerate(picks):
        error = np.abs(reconstructions[k] - textures[k]).mean(axis=2)
        axes[0][i].imshow(textures[k])
        axes[1][i].imshow(reconstructions[k])
        axes[2][i].imshow(np.clip(error * 4, 0, 1), cmap="magma", vmin=0, vmax=1)
        axes[0][i].set_title(f"{data.take[k]} {int(data.frame[k])}", fontsize=6)
    for ax, label in zip(axes[:, 0], ("held-out input", "reconstruction", "|error| x4")):
        ax.set_ylabel(label, fontsize=7)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    ctx.report.image("reconstructions.png", fig, "Held-out frames (whole blocks never trained on): input, reconstruction "
                     "from the latent mean, and the error.")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3))
    epochs = [h["epoch"] for h in result.history]
    for split in ("train", "val"):
        for name in ("total", "l1", "geometry"):
            values = [h[split].get(name, np.nan) for h in result.history]
            ax.plot(epochs, values, ("-" if split == "train" else "--"), lw=0.9, label=f"{split} {name}")
    if result.best_epoch:
        ax.axvline(result.best_epoch, color="k", ls=":", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    ctx.report.image("losses.png", fig, f"Losses per epoch (dotted: the best held-out epoch, kept); {result.stopped}.")
    plt.close(fig)

    # the most open and the most closed frame by the first PCA weight: the widest expression change in the data
    first, last = int(np.argmin(data.weights[:, 0])), int(np.argmax(data.weights[:, 0]))
    steps = np.linspace(0, 1, 8)[:, None]
    path = (1 - steps) * mu[first] + steps * mu[last]
    rng = np.random.default_rng(p.seed)
    prior = rng.standard_normal((8, mu.shape[1])).astype(np.float32)
    with torch.no_grad():
        strip = np.clip(norm.invert_texture(vae.decode(torch.from_numpy(path.astype(np.float32)))[0]), 0, 1)
        samples = np.clip(norm.invert_texture(vae.decode(torch.from_numpy(prior))[0]), 0, 1)
    fig, axes = plt.subplots(2, 8, figsize=(13, 3.6))
    for i in range(8):
        axes[0][i].imshow(strip[i])
        axes[1][i].imshow(samples[i])
        for ax in (axes[0][i], axes[1][i]):
            ax.axis("off")
    axes[0][0].set_title(f"{data.take[first]} {int(data.frame[first])}", fontsize=6)
    axes[0][-1].set_title(f"{data.take[last]} {int(data.frame[last])}", fontsize=6)
    fig.tight_layout()
    ctx.report.image("latent.png", fig, "Top: decoded along the straight line between two frames' latents (the extremes "
                     "of the first PCA weight). Bottom: decoded samples of the unit Gaussian prior.")
    plt.close(fig)
    write_rendered(ctx, heldout, p)


def rendered_picks(heldout: np.ndarray, count: int) -> np.ndarray:
    """Row indices of up to `count` held-out frames, spread evenly over the held-out rows (so over the takes)."""
    held = np.flatnonzero(heldout)
    if not len(held) or count < 1:
        return held[:0]
    return np.unique(held[np.linspace(0, len(held) - 1, min(count, len(held))).round().astype(int)])


def face_crop(mask: np.ndarray, margin: float = CROP_MARGIN) -> tuple[slice, slice]:
    """Rows and columns of mask's (H, W) bounding box grown by `margin` of its size on each side, inside the image;
    the whole image for an empty mask."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return slice(0, mask.shape[0]), slice(0, mask.shape[1])
    dr, dc = int(margin * (rows[-1] - rows[0] + 1)), int(margin * (cols[-1] - cols[0] + 1))
    return (slice(max(rows[0] - dr, 0), min(rows[-1] + dr + 1, mask.shape[0])),
            slice(max(cols[0] - dc, 0), min(cols[-1] + dc + 1, mask.shape[1])))


def write_rendered(ctx: StageContext, heldout: np.ndarray, p) -> None:
    """The figure [recorded frame | rendered decoded face | |difference|] of `p.rendered` held-out frames.

    Each frame's latent is decoded by the artifact just written (VAEArtifact.decode, what synthesis calls), its ROI
    texture pasted into the frame's own texture (stages.compositing.paste: synthesis's feathered paste), the mesh
    posed with the frame's tracked pose and the decoded weights, and rendered unlit through the calibrated camera that
    faces the face most squarely, times texture's gain for that camera (a recorded colour is the camera's gain times
    the texture's). PSNR over the face region (the pixels the tracked or the decoded mesh covers), over the ROI, and
    of the frame's own texture on its tracked mesh (what texture and track leave: the best a perfect vae could do).
    Where no EGL context can be made, the report says so instead."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from calibration.exports import read_cameras_json
    from stages.compositing import face_axes, frontal_camera, paste, unlit_mesh, unlit_renderer
    from stages.facemodel.model import FaceModel
    from stages.facemodel.posing import posed_mesh
    from stages.texture.artifact import TextureArtifact
    from stages.track.artifact import TrackArtifact

    from .artifact import VAEArtifact
    from .scores import masked_psnr_db

    title = "Decoded face on the mesh"
    picks = rendered_picks(heldout, p.rendered)
    if not len(picks):
        return
    try:
        renderer = unlit_renderer()
    except Exception as exc:  # no libEGL, no Mesa driver, no device: moderngl's errors are plain Exceptions
        ctx.log.warning(f"report: no OpenGL (EGL) context on this machine, the decoded face is not rendered ({exc})")
        ctx.report.text(f"Not rendered: this machine can make no OpenGL (EGL) context ({type(exc).__name__}: {exc}). "
                        "The decoded textures pasted back and rendered on the mesh beside the recorded frames need one "
                        "(Mesa's llvmpipe serves where there is no GPU).", title)
        return
    art = VAEArtifact.load(ctx.out_dir)
    model = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    textures = TextureArtifact.load(ctx.inputs["texture"].path)
    track = TrackArtifact.load(ctx.inputs["track"].path)
    cameras = read_cameras_json(ctx.inputs["calibrate"].file("cameras.json"))
    frames_dir = ctx.inputs["capture"].path / "frames"
    _, up, forward = face_axes(model.x0, model.landmarks)
    size = textures.size
    white = np.full((size, size, 3), 255, np.uint8)
    roi_weight = paste(np.zeros((size, size, 3), np.float32), np.ones((4, 4, 3), np.float32), model.roi)

    def as_uint8(texture: np.ndarray) -> np.ndarray:
        return (np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8)

    rows, panels, missing = [], [], []
    try:
        mesh = unlit_mesh(renderer, model.faces, model.uvs, size, len(model.x0))

        def draw(camera, vertices: np.ndarray, texture: np.ndarray, background=(0.0, 0.0, 0.0)) -> np.ndarray:
            mesh.update(vertices)
            mesh.set_texture(texture)
            return renderer.render(camera, [mesh], background)

        for k in picks:
            take, f = str(art.latents.take[k]), int(art.latents.frame[k])
            tracked = track.take(take)
            pose = tracked.pose[f]
            roi_texture, b = art.decode(art.latents.mu[k])
            camera = frontal_camera(cameras, pose, up, forward)
            image = cv2.imread(str(frames_dir / take / camera.id / f"{f:06d}.png"), cv2.IMREAD_COLOR)
            if image is None or image.shape[:2] != (camera.height, camera.width):
                missing.append(f"{take} {f} ({camera.id})")
                continue
            recorded = image[:, :, ::-1].astype(np.float32) / 255.0
            gain = np.ones(3, np.float32)
            if camera.id in textures.cameras:
                gain = textures.labels(take).gains[textures.cameras.index(camera.id)].astype(np.float32)
            full = textures.texture(take, f)
            decoded_mesh = posed_mesh(model.x0, model.basis, pose, b)
            tracked_mesh = posed_mesh(model.x0, model.basis, pose, tracked.b[f])
            decoded = np.clip(draw(camera, decoded_mesh, as_uint8(paste(full, roi_texture, model.roi)), BACKGROUND) * gain,
                              0, 1)
            roi = draw(camera, decoded_mesh, as_uint8(roi_weight)).mean(axis=2) > 0.5
            face = (draw(camera, decoded_mesh, white).mean(axis=2) > 0.5) | roi
            own = np.clip(draw(camera, tracked_mesh, as_uint8(full)) * gain, 0, 1)
            face |= draw(camera, tracked_mesh, white).mean(axis=2) > 0.5
            rows.append({"take": take, "frame": f, "camera": camera.id,
                         "psnr_face_db": round(masked_psnr_db(decoded, recorded, face), 2),
                         "psnr_roi_db": round(masked_psnr_db(decoded, recorded, roi), 2),
                         "psnr_face_own_texture_db": round(masked_psnr_db(own, recorded, face), 2),
                         "face_px": int(face.sum())})
            panels.append((recorded, decoded, np.abs(decoded - recorded).mean(axis=2) * face, face))
    finally:
        renderer.ctx.release()
    if not rows:
        ctx.report.text("Not rendered: no recorded frame for the held-out frames picked (" + ", ".join(missing) + ").", title)
        return
    fig, axes = plt.subplots(len(panels), 3, figsize=(7.5, 2.6 * len(panels)), squeeze=False)
    for r, ((recorded, decoded, error, face), row) in enumerate(zip(panels, rows)):
        crop = face_crop(face)
        axes[r][0].imshow(recorded[crop])
        axes[r][1].imshow(decoded[crop])
        axes[r][2].imshow(np.clip(error[crop] * 4, 0, 1), cmap="magma", vmin=0, vmax=1)
        axes[r][0].set_ylabel(f"{row['take']} {row['frame']}\n{row['camera']}", fontsize=7)
        axes[r][1].set_title(f"face {row['psnr_face_db']:.1f} dB, ROI {row['psnr_roi_db']:.1f} dB", fontsize=7)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    for ax, label in zip(axes[0], ("recorded", "decoded, pasted back, rendered", "|difference| x4 (face region)")):
        ax.set_title(label if ax is not axes[0][1] else f"{label}\n{ax.get_title()}", fontsize=7)
    fig.tight_layout()
    scores = "; ".join(f"{r['take']} {r['frame']}: {r['psnr_face_db']:.1f} dB (ROI {r['psnr_roi_db']:.1f}, own texture "
                       f"{r['psnr_face_own_texture_db']:.1f})" for r in rows)
    ctx.report.image("rendered.png", fig, "Held-out frames (never trained on): the recorded frame; the frame's latent "
                     "decoded (VAEArtifact.decode), its ROI texture pasted into the frame's own texture with synthesis's "
                     "feathered paste, on the mesh posed with the tracked pose and the decoded weights, rendered unlit "
                     "through the camera that faces the face most squarely (times texture's gain for that camera); the "
                     "absolute difference over the face region (the pixels the mesh covers), x4. PSNR over the face region: "
                     f"{scores}. 'Own texture': the frame's texture unchanged on its tracked mesh, what texture and track "
                     "leave (the most a perfect vae could reach)." + (f" Skipped (no recorded frame): {', '.join(missing)}."
                                                                        if missing else ""))
    plt.close(fig)
    ctx.report.table(rows, title)
    ctx.metrics.update({"psnr_render_face_db": float(np.mean([r["psnr_face_db"] for r in rows])),
                        "psnr_render_face_own_db": float(np.mean([r["psnr_face_own_texture_db"] for r in rows]))})
