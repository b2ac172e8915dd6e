"""vae: the neural face model (the paper's Fig. 3): one latent vector per frame from which a decoder rebuilds
the ROI texture and the 15 PCA weights.

run() splits roi's training set into whole blocks of frames (split.py), normalises it, trains FaceVAE with its
discriminator (model.py) through the shared trainer (stages/learning/trainer.py: checkpoints in ctx.work_dir,
so an interrupted run resumes; early stopping on the held-out blocks; deterministic from its seed), writes the
weights, config, normalisation and every frame's latent (artifact.py, read by VAEArtifact with its decode()),
scores the held-out frames (scores.py) and draws the report (report.py).
"""

from __future__ import annotations

from pipeline.context import StageContext


def run(ctx: StageContext) -> None:
    import os
    import time

    # OpenMP threads that spin while they wait slow training 6-8 times where other work shares the cores
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import numpy as np
    import torch

    from pipeline.errors import UserError
    from stages.learning.trainer import TrainConfig, resolve_device, train
    from stages.roi.artifact import RoiDataset

    from .artifact import write_index
    from .model import Normalisation, VAEConfig, VAETask
    from .params import VAEParams
    from .report import write_report
    from .scores import psnr_db, sharpness_ratio, ssim
    from .split import block_split

    p = VAEParams.model_validate(ctx.params)
    data = RoiDataset.load(ctx.inputs["roi"].path)
    textures = data.textures_float()
    if not np.isfinite(data.weights).all() or len(textures) == 0:
        raise UserError("vae: roi's training set is empty or holds NaN weights")
    try:
        heldout = block_split(data.take, data.frame, p.block_frames, p.heldout_every)
    except ValueError as exc:
        raise UserError(f"vae: {exc}") from None
    norm = Normalisation.fit(textures[~heldout], data.weights[~heldout])
    config = VAEConfig(size=data.size, components=data.weights.shape[1], latent=p.latent, width=p.width,
                       l1_weight=p.l1_weight, adversarial_weight=p.adversarial_weight, geometry_weight=p.geometry_weight,
                       kl_weight=p.kl_weight, adversarial=p.adversarial)
    tex, weights = norm.apply(textures, data.weights)
    train_cfg = TrainConfig(epochs=p.epochs, batch_size=p.batch_size, learning_rate=p.learning_rate, seed=p.seed,
                            patience=p.patience, threads=p.threads, device=p.device)
    train_idx, held_idx = torch.from_numpy(np.flatnonzero(~heldout)), torch.from_numpy(np.flatnonzero(heldout))
    progress = ctx.progress.start(p.epochs, "train")

    def on_epoch(epoch: int, epochs: int, losses: dict[str, float]) -> None:
        progress.description = "train " + " ".join(f"{k}={v:.3g}" for k, v in losses.items() if k.endswith("total"))
        progress.advance(epoch - progress.done)

    started = time.perf_counter()
    result = train(VAETask(config), (tex[train_idx], weights[train_idx]), (tex[held_idx], weights[held_idx]), train_cfg,
                   ctx.work_dir, log=ctx.log.info, progress=on_epoch)
    train_seconds = time.perf_counter() - started
    if result.stopped == "diverged":
        ctx.log.warning("training diverged (a non-finite loss): the artifact keeps the last good weights")
    vae = result.models["vae"].cpu().eval()
    torch.save(vae.state_dict(), ctx.out_dir / "model.pt")
    with torch.no_grad():
        mu, logvar = zip(*(vae.encode(tex[i:i + 64], weights[i:i + 64]) for i in range(0, len(tex), 64)))
        mu, logvar = torch.cat(mu), torch.cat(logvar)
        rec_tex, rec_w = zip(*(vae.decode(mu[i:i + 64]) for i in range(0, len(mu), 64)))
    rec_textures, rec_weights = norm.invert(torch.cat(rec_tex), torch.cat(rec_w))
    rec_textures = np.clip(rec_textures, 0, 1)
    np.savez(ctx.out_dir / "latents.npz", mu=mu.numpy(), logvar=logvar.numpy(), take=data.take, frame=data.frame,
             heldout=heldout)
    write_index(ctx.out_dir, config, norm, {"block_frames": p.block_frames, "heldout_every": p.heldout_every}, result)
    with torch.no_grad():  # one frame, batch 1, as synthesis will call it
        z = mu[:1].clone()
        vae.decode(z)
        t0 = time.perf_counter()
        for _ in range(20):
            vae.decode(z)
        decode_ms = 1000 * (time.perf_counter() - t0) / 20
    spread = data.weights.std(axis=0)
    used = spread > 0.01 * spread.max()
    err = (rec_weights[heldout] - data.weights[heldout])[:, used] / spread[used]
    ctx.metrics.update({
        "frames": len(textures), "heldout_frames": int(heldout.sum()), "epochs": len(result.history),
        "best_epoch": result.best_epoch, "diverged": int(result.stopped == "diverged"), "train_seconds": train_seconds,
        "psnr_test_db": float(psnr_db(rec_textures[heldout], textures[heldout]).mean()),
        "ssim_test": float(ssim(rec_textures[heldout], textures[heldout]).mean()),
        "pca_rmse_test": float(np.sqrt((err**2).mean())),
        "psnr_train_db": float(psnr_db(rec_textures[~heldout], textures[~heldout]).mean()),
        "sharpness_ratio": sharpness_ratio(rec_textures[heldout], textures[heldout]),
        "decode_ms": decode_ms, "latent": p.latent, "device": str(resolve_device(p.device)),
    })
    write_report(ctx, data, textures, rec_textures, heldout, mu.numpy(), vae, norm, result, p)
