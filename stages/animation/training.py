"""The trainings of the animation networks on seeded test splits of the annotated sequences: per split the
normalisation of the training latents and the training windows, AnimationNet with the next label and the
current-label-only ablation through the shared trainer, and the held-out sequences decoded with their true timing.
The stage's own split gives the artifact's network; the further splits give the means it reports beside (7 held-out
sequences make one split noisy). The trainings run side by side in worker processes."""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from .data import Corpus, LatentNormalisation, split_sequences, steps
from .decode import decode_script
from .model import AnimationConfig, AnimationTask
from .params import AnimationParams

if TYPE_CHECKING:
    from stages.learning.trainer import TrainResult


@dataclass
class SplitRun:
    test: np.ndarray  # (S,) bool: the held-out sequences
    norm: LatentNormalisation  # of the training sequences' latents
    zn: list[np.ndarray]  # every sequence's latents, normalised
    style_of: np.ndarray  # (S,) each training sequence's style row; -1 for a held-out one
    train_data: tuple[torch.Tensor, ...]  # training windows (data.Steps.arrays)
    test_data: tuple[torch.Tensor, ...]  # the held-out sequences' windows: early stopping
    test_steps: tuple[torch.Tensor, ...]  # the held-out sequences' every step, windows of one: the one-step figure
    results: dict[str, TrainResult]  # "next" (and "current", the ablation)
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


def seeded_splits(corpus: Corpus, p: AnimationParams) -> tuple[list[int], list[np.ndarray]]:
    """The seeds (p.seed, p.seed + 1, ...) and test splits of p.splits trainings: the stage's own first, whose network
    is the artifact's; the others give the means."""
    seeds = [p.seed + k for k in range(p.splits)]
    label_sets = [set(s.label.tolist()) for s in corpus.scripts]
    return seeds, [split_sequences(corpus.kinds, label_sets, p.test_fraction, seed) for seed in seeds]


def prepare_split(corpus: Corpus, test: np.ndarray, window: int) -> SplitRun:
    """A split's data before training: the normalisation of its training latents, every sequence normalised by it,
    the training sequences' style rows, and both sides as windows of `window` steps (data.steps). A split with no
    training window (sequences of `window` frames or fewer) is refused."""
    from pipeline.errors import UserError

    train_idx = np.flatnonzero(~test)
    norm = LatentNormalisation.fit(np.concatenate([corpus.latents[i] for i in train_idx]))
    zn = [norm.apply(z) for z in corpus.latents]
    style_of = np.full(len(corpus.ids), -1)
    style_of[train_idx] = np.arange(len(train_idx))

    def tensors(idx: np.ndarray, steps_per_window: int) -> tuple[torch.Tensor, ...]:
        s = steps([corpus.scripts[i] for i in idx], [zn[i] for i in idx], [int(style_of[i]) for i in idx],
                  steps_per_window)
        return tuple(torch.from_numpy(a) for a in s.arrays())

    train_data = tensors(train_idx, window)
    if len(train_data[0]) == 0:
        longest = max(len(corpus.scripts[i].frames) for i in train_idx)
        raise UserError(f"animation: no training window of {window} steps: the longest training sequence has "
                        f"{longest} frames (lower `window`)")
    test_idx = np.flatnonzero(test)
    return SplitRun(test, norm, zn, style_of, train_data, tensors(test_idx, window), tensors(test_idx, 1), {}, {})


def train_network(split: SplitRun, context: str, latent: int, p: AnimationParams, n_labels: int, seed: int,
                  folder: Path) -> tuple[TrainResult, float, list[str]]:
    """One network (context "next" or the ablation "current") trained on the split's training windows, early-stopped
    on its test windows, at one torch thread: deterministic from `seed` wherever it runs. Checkpoints in folder.
    Returns the trainer's result, the seconds it took and the trainer's log lines."""
    from stages.learning.trainer import TrainConfig, train

    cfg = TrainConfig(epochs=p.epochs, batch_size=p.batch_size, learning_rate=p.learning_rate, lr_decay=p.lr_decay,
                      drop_last=True, seed=seed, patience=p.patience, threads=1, device="cpu")
    config = AnimationConfig(latent=latent, labels=n_labels, styles=int((~split.test).sum()), feature=p.feature,
                             label_embedding=p.label_embedding, style_dim=p.style_dim, style_weight=p.style_weight,
                             timestamp_weight=p.timestamp_weight, context=context, input_noise=p.input_noise)
    lines: list[str] = []
    started = time.perf_counter()
    result = train(AnimationTask(config), split.train_data, split.test_data, cfg, folder, log=lines.append)
    return result, time.perf_counter() - started, lines


def train_splits(corpus: Corpus, tests: list[np.ndarray], seeds: list[int], p: AnimationParams, n_labels: int,
                 folders: list[Path], done: Callable[[int, str, TrainResult, float, list[str]], None] | None = None
                 ) -> list[SplitRun]:
    """Both networks (the ablation where p.ablation) of every split (tests[k], trained from seeds[k], checkpoints in
    folders[k]/<next|current>), p.workers trainings at a time in their own processes, one torch thread each (the
    network is small: one thread trains it faster than two, and the weights do not depend on the worker count).
    done(split, context, result, seconds, log lines) as each finishes; a diverged training stops the others."""
    from pipeline.errors import UserError

    splits = [prepare_split(corpus, test, p.window) for test in tests]
    contexts = ["next", "current"] if p.ablation else ["next"]
    jobs = [(k, c) for k in range(len(splits)) for c in contexts]
    latent = corpus.latents[0].shape[1]
    args = [(splits[k], c, latent, p, n_labels, seeds[k], folders[k] / c) for k, c in jobs]
    workers = min(p.workers, len(jobs))
    pool = None
    try:
        if workers == 1:
            finished = zip(jobs, (train_network(*a) for a in args))
        else:
            pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
            futures = {pool.submit(train_network, *a): job for job, a in zip(jobs, args)}
            finished = ((futures[f], f.result()) for f in as_completed(futures))
        for (k, context), (result, seconds, lines) in finished:
            if done is not None:
                done(k, context, result, seconds, lines)
            if result.stopped == "diverged":
                raise UserError(f"animation: training ({context}, seed {seeds[k]}) diverged; see the log")
            splits[k].results[context], splits[k].seconds[context] = result, seconds
    except BaseException:
        if pool is not None:  # the trainings still running are of no use now: stop them rather than wait
            for process in list((getattr(pool, "_processes", None) or {}).values()):  # the pool's own, by pid
                process.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
        raise
    if pool is not None:
        pool.shutdown()
    return splits
