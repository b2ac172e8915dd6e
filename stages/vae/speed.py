"""How fast the vae trains and decodes on this machine: the stage's `decode_ms` and the benchmark's figures.

Training throughput is frames per second of `VAETask.train_step` (encoder, decoder, discriminator and both
optimiser steps, as the trainer calls it, torch's deterministic mode on), after one warm-up step; decode
latency is milliseconds per `FaceVAE.decode` of one latent (batch 1, what synthesis calls per frame), the median
call after one warm-up call. Inputs are the normalised tensors the networks see; random ones of the right shapes where no
data are given (the cost does not depend on the values).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from .model import FaceVAE, VAEConfig, VAETask


def decode_latency_ms(vae: FaceVAE, z: Tensor, repeats: int = 20) -> float:
    """Milliseconds per vae.decode(z) (z (1, L): one frame at batch 1), the median of `repeats` calls: a latency, which
    one call held up by another process on the machine should not move as it moves a mean."""
    times = []
    with torch.no_grad():
        vae.decode(z)
        for _ in range(repeats):
            t0 = time.perf_counter()
            vae.decode(z)
            times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


@dataclass(frozen=True)
class Speed:
    train_frames_per_s: float
    decode_ms: float
    batch_size: int
    steps: int
    threads: int


def measure(config: VAEConfig, texture: Tensor | None = None, weights: Tensor | None = None, batch_size: int = 16,
            steps: int = 3, repeats: int = 20, threads: int = 2, seed: int = 0) -> Speed:
    """Training frames per second over `steps` steps of `batch_size` frames (cycled from texture (N, C, S, S) and
    weights (N, K), normalised; random where None) and decode milliseconds per frame at batch 1, on the CPU with
    `threads` torch threads (restored afterwards, as is the deterministic mode)."""
    if steps < 1 or batch_size < 1 or repeats < 1 or threads < 1:
        raise ValueError("steps, batch_size, repeats and threads must be >= 1")
    generator = torch.Generator().manual_seed(seed)
    if texture is None or weights is None:
        texture = torch.randn(batch_size, config.channels, config.size, config.size, generator=generator)
        weights = torch.randn(batch_size, config.components, generator=generator)
    previous = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
                torch.get_num_threads())
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        task = VAETask(config)
        models = task.models()
        optimisers = task.optimisers(models, 1e-3)
        for m in models.values():
            m.train()
        n = len(texture)

        def batch(i: int) -> tuple[Tensor, Tensor]:
            idx = (torch.arange(batch_size) + i * batch_size) % n
            return texture[idx], weights[idx]

        task.train_step(models, optimisers, batch(0))  # warm-up: allocations, the first call's dispatch
        t0 = time.perf_counter()
        for i in range(steps):
            task.train_step(models, optimisers, batch(i + 1))
        fps = steps * batch_size / (time.perf_counter() - t0)
        vae = models["vae"].eval()
        decode_ms = decode_latency_ms(vae, torch.randn(1, config.latent, generator=generator), repeats)
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        torch.set_num_threads(previous[2])
    return Speed(fps, decode_ms, batch_size, steps, threads)
