"""The trainer the neural stages share: epochs, seeded batches, validation, early stopping, checkpoints, resume.

nerfstudio's split: a stage's networks are plain nn.Modules without I/O, and its `Task` says how one batch
trains and how one batch is scored; this module owns everything around that. Runs are deterministic: the
same data, task and seed give bitwise-identical weights on the same machine, and a run interrupted and
resumed from folder/checkpoints/last.pt ends where the uninterrupted one does. That holds because every
random stream is re-derived from (seed, epoch) at the start of each epoch rather than carried along, so
resuming at epoch e needs no saved generator state.
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

CHECKPOINT = Path("checkpoints") / "last.pt"
FINISHED = ("converged", "early_stopping", "max_epochs")
# the settings that change what a run computes: a checkpoint made with others is not resumed
RESUME_KEYS = ("seed", "batch_size", "learning_rate", "lr_decay", "drop_last")


@dataclass
class TrainConfig:
    epochs: int = 100
    batch_size: int = 16
    learning_rate: float = 1e-3
    # exponential decay per epoch: epoch e (from 1) trains at learning_rate * lr_decay ** (e - 1); set from the
    # epoch number, so a resumed run needs no scheduler state
    lr_decay: float = 1.0
    # leave out a last batch shorter than batch_size (a batch-norm net cannot train on a batch of one)
    drop_last: bool = False
    seed: int = 0
    patience: int = 10  # early stopping on the validation loss (epochs without improvement)
    checkpoint_every: int = 5  # epochs
    threads: int = 2
    device: str = "auto"  # auto: cuda when available, else cpu
    # patience ran out with the last validation total within this (relative) of the best: "converged" (a
    # plateau); above it: "early_stopping" (validation rising: over-fitting)
    tolerance: float = 0.01

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.patience < 1 or self.checkpoint_every < 1 or self.threads < 1:
            raise ValueError(f"train settings must be >= 1: {self}")
        if not 0 < self.lr_decay <= 1:
            raise ValueError(f"lr_decay must be in (0, 1], not {self.lr_decay}")


class Task(Protocol):
    """What a stage plugs in. Batches are tuples of tensors already on the training device."""

    def models(self) -> dict[str, nn.Module]: ...  # e.g. {"vae": ..., "discriminator": ...}

    def optimisers(self, models: dict[str, nn.Module], lr: float) -> dict[str, Optimizer]: ...

    def train_step(self, models: dict[str, nn.Module], optimisers: dict[str, Optimizer],
                   batch: tuple[Tensor, ...]) -> dict[str, float]: ...  # does its own zero_grad/backward/step

    def validation_loss(self, models: dict[str, nn.Module], batch: tuple[Tensor, ...]) -> dict[str, float]: ...
    # must include "total"; called under torch.no_grad() with the models in eval mode


@dataclass
class TrainResult:
    models: dict[str, nn.Module]  # the best-validation weights loaded
    history: list[dict]  # per epoch: {"epoch", "train": {loss: mean}, "val": {loss: mean}, "seconds", "lr"}
    best_epoch: int  # 0: no epoch finished (diverged in the first): the initial weights
    epochs_run: int  # epochs in the history, those of earlier (resumed) calls included
    stopped: str  # converged | early_stopping | max_epochs | diverged
    seconds: float  # this call's wall time
    resumed_from: int = 0  # the checkpoint's epoch this call went on from; 0: a fresh start
    device: str = "cpu"


@dataclass
class _State:
    epoch: int = 0
    history: list[dict] = field(default_factory=list)
    best: dict[str, dict[str, Tensor]] = field(default_factory=dict)
    best_epoch: int = 0
    best_val: float = math.inf
    since_best: int = 0
    stopped: str | None = None


def derived_seed(seed: int, epoch: int, stream: int) -> int:
    """A 32-bit seed for one random stream of one epoch (0: torch/numpy/random globals, 1: batch order)."""
    return int(np.random.SeedSequence([seed, epoch, stream]).generate_state(1)[0])


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)  # also seeds every CUDA device
    np.random.seed(seed)
    random.seed(seed)


def batches(data: tuple[Tensor, ...], size: int, generator: torch.Generator | None,
            device: torch.device, drop_last: bool = False) -> Iterator[tuple[Tensor, ...]]:
    """Batches of `size` (the last one may be short, or left out with drop_last): a permutation drawn with
    `generator`, or in order."""
    n = len(data[0])
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    stop = n - n % size if drop_last and n >= size else n
    for start in range(0, stop, size):
        idx = order[start:start + size]
        yield tuple(t[idx].to(device) for t in data)


def _check(data: tuple[Tensor, ...], what: str) -> int:
    if not isinstance(data, tuple | list) or not data:
        raise ValueError(f"{what} data must be a non-empty tuple of tensors")
    lengths = {len(t) for t in data}
    if len(lengths) != 1:
        raise ValueError(f"{what} tensors differ in their first dimension: {sorted(lengths)}")
    return lengths.pop()


def _copy(models: dict[str, nn.Module]) -> dict[str, dict[str, Tensor]]:
    return {name: {k: v.detach().clone() for k, v in m.state_dict().items()} for name, m in models.items()}


def _weighted_means(sums: dict[str, float], count: int) -> dict[str, float]:
    return {k: v / count for k, v in sums.items()}


def _evaluate(task: Task, models: dict[str, nn.Module], data: tuple[Tensor, ...], size: int,
              device: torch.device) -> dict[str, float]:
    for m in models.values():
        m.eval()
    sums: dict[str, float] = {}
    count = 0
    with torch.no_grad():
        for batch in batches(data, size, None, device):
            n = len(batch[0])
            for k, v in task.validation_loss(models, batch).items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            count += n
    for m in models.values():
        m.train()
    if "total" not in sums:
        raise ValueError("the task's validation_loss must return a 'total'")
    return _weighted_means(sums, count)


def _format(losses: dict[str, float]) -> str:
    keys = ["total"] + sorted(k for k in losses if k != "total")
    return " ".join(f"{k} {losses[k]:.5g}" for k in keys if k in losses)


def train(task: Task, train_data: tuple[Tensor, ...], val_data: tuple[Tensor, ...] | None, config: TrainConfig,
          folder: Path, log: Callable[[str], None] | None = None,
          progress: Callable[[int, int, dict[str, float]], None] | None = None) -> TrainResult:
    """Train `task` on train_data, stopping early on val_data's "total" (val_data None or empty: the training
    data are scored instead, and early stopping then only catches a plateau).

    Resumes from folder/checkpoints/last.pt when present (written every config.checkpoint_every epochs and at
    the end); a finished run's checkpoint returns at once, unless it stopped at max_epochs and config.epochs is
    now larger. A non-finite training or validation loss stops the run as "diverged": last.pt is left as it was
    (the last good checkpoint) and the best weights before the divergence are returned.

    log receives one line per epoch; progress(epoch, epochs, {"train_<loss>": ..., "val_<loss>": ...}) is called
    after each epoch's checkpoint, so an exception raised from it interrupts a run that a later call resumes.
    Sets torch's deterministic mode and thread count for the call, and restores both afterwards.
    """
    log = log or (lambda line: None)
    _check(train_data, "training")
    if val_data is not None and (not len(val_data) or len(val_data[0]) == 0):
        val_data = None
    if val_data is not None:
        _check(val_data, "validation")
    device = resolve_device(config.device)
    if device.type == "cuda":
        # cuBLAS is deterministic only with a fixed workspace; it must be set before its first use
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.benchmark = False
    previous = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
                torch.get_num_threads())
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(config.threads)
    try:
        return _train(task, tuple(train_data), tuple(val_data) if val_data is not None else None, config, Path(folder),
                      device, log, progress)
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        torch.set_num_threads(previous[2])


def _save(path: Path, models: dict[str, nn.Module], optimisers: dict[str, Optimizer], state: _State,
          config: TrainConfig) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "models": {k: m.state_dict() for k, m in models.items()},
        "optimisers": {k: o.state_dict() for k, o in optimisers.items()},
        "epoch": state.epoch, "history": state.history, "best": state.best, "best_epoch": state.best_epoch,
        "best_val": state.best_val, "since_best": state.since_best, "stopped": state.stopped,
        "config": {k: getattr(config, k) for k in RESUME_KEYS},
    }
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # atomic: an interruption mid-write leaves the previous checkpoint whole


def _load(path: Path, models: dict[str, nn.Module], optimisers: dict[str, Optimizer], config: TrainConfig,
          device: torch.device, log: Callable[[str], None]) -> _State | None:
    if not path.exists():
        return None
    ck = torch.load(path, map_location=device, weights_only=True)
    made = ck.get("config", {})
    changed = [k for k in RESUME_KEYS if made.get(k) != getattr(config, k)]
    if changed:
        log(f"checkpoint {path} was made with other {', '.join(changed)} ({made}); starting afresh")
        return None
    if set(ck["models"]) != set(models):
        raise ValueError(f"checkpoint {path} holds models {sorted(ck['models'])}, the task has {sorted(models)}")
    for name, m in models.items():
        m.load_state_dict(ck["models"][name])
    for name, o in optimisers.items():
        o.load_state_dict(ck["optimisers"][name])
    return _State(ck["epoch"], ck["history"], ck["best"], ck["best_epoch"], ck["best_val"], ck["since_best"], ck["stopped"])


def _train(task: Task, train_data: tuple[Tensor, ...], val_data: tuple[Tensor, ...] | None, config: TrainConfig,
           folder: Path, device: torch.device, log: Callable[[str], None],
           progress: Callable[[int, int, dict[str, float]], None] | None) -> TrainResult:
    start = time.perf_counter()
    path = folder / CHECKPOINT
    seed_everything(config.seed)  # before models(): the initial weights are the seed's too
    models = {name: m.to(device) for name, m in task.models().items()}
    optimisers = task.optimisers(models, config.learning_rate)
    state = _load(path, models, optimisers, config, device, log)
    resumed_from = 0
    if state is None:
        state = _State(best=_copy(models))
    else:
        resumed_from = state.epoch
        if state.stopped in FINISHED and not (state.stopped == "max_epochs" and config.epochs > state.epoch):
            log(f"checkpoint {path}: finished at epoch {state.epoch} ({state.stopped}); nothing to train")
            return _result(models, state, start, resumed_from, device)
        state.stopped = None
        log(f"resuming from {path} at epoch {state.epoch}")
    for m in models.values():
        m.train()
    val_name = "val" if val_data is not None else "val (on the training data)"
    for epoch in range(state.epoch + 1, config.epochs + 1):
        t0 = time.perf_counter()
        seed_everything(derived_seed(config.seed, epoch, 0))  # sampling, dropout, a task's own numpy draws
        order = torch.Generator().manual_seed(derived_seed(config.seed, epoch, 1))
        for optimiser in optimisers.values():
            for group in optimiser.param_groups:
                group["lr"] = config.learning_rate * config.lr_decay ** (epoch - 1)
        sums: dict[str, float] = {}
        rows = 0
        bad: str | None = None
        for i, batch in enumerate(batches(train_data, config.batch_size, order, device, config.drop_last)):
            losses = task.train_step(models, optimisers, batch)
            bad = next((f"{k} = {v}" for k, v in losses.items() if not math.isfinite(v)), None)
            if bad:
                bad += f" in batch {i + 1}"
                break
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(batch[0])
            rows += len(batch[0])
        val = _evaluate(task, models, val_data if val_data is not None else train_data, config.batch_size, device) \
            if not bad else {}
        if not bad and not math.isfinite(val["total"]):
            bad = f"validation total = {val['total']}"
        if bad:
            state.stopped = "diverged"
            log(f"epoch {epoch}/{config.epochs}: training diverged ({bad}); stopping with the best weights so far "
                f"(epoch {state.best_epoch}); {path} keeps the last good checkpoint")
            break
        train_means = _weighted_means(sums, rows)
        state.epoch = epoch
        improved = val["total"] < state.best_val
        if improved:
            state.best, state.best_epoch, state.best_val, state.since_best = _copy(models), epoch, val["total"], 0
        else:
            state.since_best += 1
        state.history.append({"epoch": epoch, "train": train_means, "val": val, "seconds": time.perf_counter() - t0,
                              "lr": config.learning_rate * config.lr_decay ** (epoch - 1)})
        if state.since_best >= config.patience:
            plateau = val["total"] <= state.best_val + config.tolerance * abs(state.best_val)
            state.stopped = "converged" if plateau else "early_stopping"
        elif epoch == config.epochs:
            state.stopped = "max_epochs"
        if state.stopped or epoch % config.checkpoint_every == 0:
            _save(path, models, optimisers, state, config)
        log(f"epoch {epoch}/{config.epochs}: train {_format(train_means)} | {val_name} {_format(val)}"
            f"{' (best)' if improved else ''} | {time.perf_counter() - t0:.2f} s"
            + (f" | stopped: {state.stopped}, best epoch {state.best_epoch}" if state.stopped else ""))
        if progress is not None:
            progress(epoch, config.epochs, {**{f"train_{k}": v for k, v in train_means.items()},
                                            **{f"val_{k}": v for k, v in val.items()}})
        if state.stopped:
            break
    return _result(models, state, start, resumed_from, device)


def _result(models: dict[str, nn.Module], state: _State, start: float, resumed_from: int,
            device: torch.device) -> TrainResult:
    for name, m in models.items():
        m.load_state_dict(state.best[name])
        m.eval()
    return TrainResult(models, state.history, state.best_epoch, len(state.history), state.stopped or "max_epochs",
                       time.perf_counter() - start, resumed_from, str(device))
