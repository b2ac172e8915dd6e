"""One training of the vae on roi's training set, as the stage runs it and as its benchmark repeats it (the
sharpness with and without the adversarial term): the block split, the normalisation, the shared trainer, and
every frame's latent and reconstruction from the best epoch's weights."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .model import FaceVAE, Normalisation, VAEConfig
from .params import VAEParams


@dataclass
class Fit:
    config: VAEConfig
    norm: Normalisation
    heldout: np.ndarray  # (N,) bool, the block split
    textures: np.ndarray  # (N, S, S, 3) float32 in [0, 1]: roi's textures, the targets
    vae: FaceVAE  # the best epoch's weights, on the CPU, in eval mode
    result: object  # stages.learning.trainer.TrainResult
    mu: torch.Tensor  # (N, L) the posterior means
    logvar: torch.Tensor  # (N, L)
    reconstructions: np.ndarray  # (N, S, S, 3) decoded from mu, clipped to [0, 1]
    weights: np.ndarray  # (N, K) decoded PCA weights
    train_seconds: float


def fit(data, p: VAEParams, work_dir: Path, log: Callable[[str], None] | None = None,
        progress: Callable[[int, int, dict[str, float]], None] | None = None) -> Fit:
    """Train the vae on `data` (a RoiDataset) with params `p`, checkpoints in work_dir (resumed from there).
    Raises UserError for an empty or NaN training set or a split that leaves a side empty."""
    from pipeline.errors import UserError
    from stages.learning.trainer import TrainConfig, train

    from .model import VAETask
    from .split import block_split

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
    started = time.perf_counter()
    result = train(VAETask(config), (tex[train_idx], weights[train_idx]), (tex[held_idx], weights[held_idx]), train_cfg,
                   work_dir, log=log, progress=progress)
    train_seconds = time.perf_counter() - started
    vae = result.models["vae"].cpu().eval()
    with torch.no_grad():
        mu, logvar = zip(*(vae.encode(tex[i:i + 64], weights[i:i + 64]) for i in range(0, len(tex), 64)))
        mu, logvar = torch.cat(mu), torch.cat(logvar)
        rec_tex, rec_w = zip(*(vae.decode(mu[i:i + 64]) for i in range(0, len(mu), 64)))
    rec_textures, rec_weights = norm.invert(torch.cat(rec_tex), torch.cat(rec_w))
    return Fit(config, norm, heldout, textures, vae, result, mu, logvar, np.clip(rec_textures, 0, 1), rec_weights,
               train_seconds)
