"""The held-out split of the neural stages: whole blocks of consecutive frames of each take, never chosen
from annotations, so that an annotation fix never retrains the vae (DESIGN)."""

from __future__ import annotations

import numpy as np


def block_split(take: np.ndarray, frame: np.ndarray, block_frames: int, every: int) -> np.ndarray:
    """(N,) bool, True for held-out rows: frame // block_frames is a row's block within its take, and every
    `every`-th block (counting from the (every // 2)-th, so a take's first and last blocks train) is held out.
    Raises ValueError where a split would leave either side empty."""
    block = np.asarray(frame) // block_frames
    heldout = block % every == every // 2
    if not heldout.any():
        longest = max(int(np.max(np.asarray(frame)[np.asarray(take) == t])) + 1 for t in np.unique(take))
        raise ValueError(f"no block is held out: the longest take has {longest} frames, the split needs at least "
                         f"{(every // 2 + 1) * block_frames} (block_frames {block_frames}, heldout_every {every})")
    if heldout.all():
        raise ValueError("every frame would be held out: no frames to train on")
    return heldout
