"""One training of the animation networks on one test split of the annotated sequences: the normalisation of the
training latents, the training steps, AnimationNet with the next label and the current-label-only ablation through
the shared trainer, and the held-out sequences decoded with their true timing. The stage runs it on its own split
and again on further seeded splits, whose means it reports beside (7 held-out sequences make one split noisy)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .data import Corpus, LatentNormalisation, steps
from .decode import decode_script
from .model import AnimationConfig, AnimationTask
from .params import AnimationParams


@dataclass
class SplitRun:
    test: np.ndarray  # (S,) bool: the held-out sequences
    norm: LatentNormalisation  # of the training sequences' latents
    zn: list[np.ndarray]  # every sequence's latents, normalised
    style_of: np.ndarray  # (S,) each training sequence's style row; -1 for a held-out one
    train_data: tuple[torch.Tensor, ...]
    test_data: tuple[torch.Tensor, ...]
    results: dict[str, object]  # "next" (and "current", the ablation) -> stages.learning.trainer.TrainResult
    seconds: dict[str, float]

    @property
    def train_idx(self) -> np.ndarray:
        return np.flatnonzero(~self.test)

    @property
    def test_idx(self) -> np.ndarray:
        return np.flatnonzero(self.test)

    def network(self, context: str = "next"):
        return self.results[context].models["animation"]

    def styles(self) -> np.ndarray:
        """(training sequences, style_dim) the learned style vectors."""
        return self.network().styles.weight.detach().numpy()

    def decoded(self, corpus: Corpus, idx: np.ndarray, context: str = "next", own_style: bool = False) -> list[np.ndarray]:
        """Latents (normalised) of sequences idx decoded with their true timing from a zero start; training sequences
        with their learned style where own_style, else the zero style."""
        styles = self.styles()
        model = self.network(context)
        return [decode_script(model, corpus.scripts[i], styles[self.style_of[i]] if own_style and self.style_of[i] >= 0
                              else None).z for i in idx]


def train_split(corpus: Corpus, test: np.ndarray, p: AnimationParams, n_labels: int, seed: int, work_dir: Path,
                log: Callable[[str], None] | None = None,
                progress: Callable[[str, int, int, dict[str, float]], None] | None = None) -> SplitRun:
    """Both networks trained on the sequences not in `test`, early-stopped on those in it, deterministic from `seed`;
    checkpoints in work_dir/<next|current>. progress(context, epoch, epochs, losses) after each epoch."""
    from pipeline.errors import UserError
    from stages.learning.trainer import TrainConfig, train

    train_idx = np.flatnonzero(~test)
    norm = LatentNormalisation.fit(np.concatenate([corpus.latents[i] for i in train_idx]))
    zn = [norm.apply(z) for z in corpus.latents]
    style_of = np.full(len(corpus.ids), -1)
    style_of[train_idx] = np.arange(len(train_idx))

    def tensors(idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        s = steps([corpus.scripts[i] for i in idx], [zn[i] for i in idx], [int(style_of[i]) for i in idx])
        return tuple(torch.from_numpy(a) for a in (s.z, s.timestamp, s.label, s.next_label, s.style, s.target_z,
                                                   s.target_timestamp))

    train_data, test_data = tensors(train_idx), tensors(np.flatnonzero(test))
    cfg = TrainConfig(epochs=p.epochs, batch_size=p.batch_size, learning_rate=p.learning_rate, lr_decay=p.lr_decay,
                      drop_last=True, seed=seed, patience=p.patience, threads=p.threads, device="cpu")
    results, seconds = {}, {}
    for context in ["next", "current"] if p.ablation else ["next"]:
        config = AnimationConfig(latent=corpus.latents[0].shape[1], labels=n_labels, styles=len(train_idx),
                                 feature=p.feature, label_embedding=p.label_embedding, style_dim=p.style_dim,
                                 style_weight=p.style_weight, timestamp_weight=p.timestamp_weight, context=context,
                                 input_noise=p.input_noise)
        on_epoch = None if progress is None else (
            lambda epoch, epochs, losses, name=context: progress(name, epoch, epochs, losses))
        started = time.perf_counter()
        results[context] = train(AnimationTask(config), train_data, test_data, cfg, work_dir / context, log=log,
                                 progress=on_epoch)
        seconds[context] = time.perf_counter() - started
        if results[context].stopped == "diverged":
            raise UserError(f"animation: training ({context}) diverged; see the log")
    return SplitRun(test, norm, zn, style_of, train_data, test_data, results, seconds)
