"""vae: the neural face model (the paper's Fig. 3): one latent vector per frame from which a decoder rebuilds
the ROI texture and the 15 PCA weights.

run() splits roi's training set into whole blocks of frames (split.py), normalises it and trains FaceVAE with its
discriminator (model.py) through the shared trainer (training.py, on stages/learning/trainer.py: checkpoints in
ctx.work_dir, so an interrupted run resumes; early stopping on the held-out blocks; deterministic from its seed),
writes the weights, config, normalisation and every frame's latent (artifact.py, read by VAEArtifact with its
decode()), scores the held-out frames (scores.py, speed.py) and draws the report (report.py), whose decoded
textures are pasted back into their frames' textures and rendered beside the recorded frames (texture, track,
calibrate, facemodel and capture are read for that alone). bench.py: `facestudio bench vae`.
"""

from __future__ import annotations

from pipeline.context import StageContext


def run(ctx: StageContext) -> None:
    from stages.learning import set_openmp_spin

    set_openmp_spin()
    import numpy as np
    import torch

    from stages.learning.trainer import resolve_device
    from stages.roi.artifact import RoiDataset

    from .artifact import write_index
    from .params import VAEParams
    from .report import write_report
    from .scores import psnr_db, sharpness_ratio, ssim
    from .speed import decode_latency_ms
    from .training import fit

    p = VAEParams.model_validate(ctx.params)
    data = RoiDataset.load(ctx.inputs["roi"].path)
    progress = ctx.progress.start(p.epochs, "train")

    def on_epoch(epoch: int, epochs: int, losses: dict[str, float]) -> None:
        progress.description = "train " + " ".join(f"{k}={v:.3g}" for k, v in losses.items() if k.endswith("total"))
        progress.advance(epoch - progress.done)

    fitted = fit(data, p, ctx.work_dir, log=ctx.log.info, progress=on_epoch)
    result, vae, heldout, textures = fitted.result, fitted.vae, fitted.heldout, fitted.textures
    rec_textures = fitted.reconstructions
    if result.stopped == "diverged":
        ctx.log.warning("training diverged (a non-finite loss): the artifact keeps the last good weights")
    torch.save(vae.state_dict(), ctx.out_dir / "model.pt")
    np.savez(ctx.out_dir / "latents.npz", mu=fitted.mu.numpy(), logvar=fitted.logvar.numpy(), take=data.take, frame=data.frame,
             heldout=heldout)
    write_index(ctx.out_dir, fitted.config, fitted.norm, {"block_frames": p.block_frames, "heldout_every": p.heldout_every},
                result)
    decode_ms = decode_latency_ms(vae, fitted.mu[:1].clone(), 20)  # one frame, batch 1, as synthesis will call it
    spread = data.weights.std(axis=0)
    used = spread > 0.01 * spread.max()
    err = (fitted.weights[heldout] - data.weights[heldout])[:, used] / spread[used]
    ctx.metrics.update({
        "frames": len(textures), "heldout_frames": int(heldout.sum()), "epochs": len(result.history),
        "best_epoch": result.best_epoch, "diverged": int(result.stopped == "diverged"), "train_seconds": fitted.train_seconds,
        "psnr_test_db": float(psnr_db(rec_textures[heldout], textures[heldout]).mean()),
        "ssim_test": float(ssim(rec_textures[heldout], textures[heldout]).mean()),
        "pca_rmse_test": float(np.sqrt((err**2).mean())),
        "psnr_train_db": float(psnr_db(rec_textures[~heldout], textures[~heldout]).mean()),
        "sharpness_ratio": sharpness_ratio(rec_textures[heldout], textures[heldout]),
        "decode_ms": decode_ms, "latent": p.latent, "device": str(resolve_device(p.device)),
    })
    write_report(ctx, data, textures, rec_textures, heldout, fitted.mu.numpy(), vae, fitted.norm, result, p)
