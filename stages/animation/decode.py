"""Auto-regressive decoding, as the paper describes it: the one function the preview stage, `animate` and the
animation report share.

The last latent starts at zeros (the mean face, in the normalised space) once. Each step feeds the last latent,
the time-stamp, the current and next label and the style to the network and takes head B's prediction. The
network predicts the time-stamp too, so it decides how long each label lasts: a predicted time-stamp >= 1 ends
the label's segment, the next label begins and the time-stamp resets to 0. ">= 1" is read to the nearest step
(>= 1 - increment / 2): the training target at a segment's last step is exactly 1, so a prediction a hair
below it must end the segment too, or every label would last a frame longer than it was recorded. A speed factor scales the
time-stamp's increments (< 1 slower, > 1 faster). `decode_script` instead forces the labels and time-stamps of
a known timing (the annotation's) and leaves only the latents free: the held-out test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .data import Script
from .model import AnimationNet

# a label ends after at most this many steps at speed 1, whatever the network predicts (4 s at 25 fps)
MAX_SEGMENT_STEPS = 100


@dataclass(frozen=True)
class Decoded:
    z: np.ndarray  # (T, L) normalised latents; frame 0 is the start (zeros)
    label: np.ndarray  # (T,) the label whose segment each frame belongs to
    timestamp: np.ndarray  # (T,)

    @property
    def frames(self) -> int:
        return len(self.z)

    def durations(self) -> list[int]:
        """Frames per label in the order decoded."""
        starts = np.flatnonzero(self.timestamp == 0)
        return np.diff(np.append(starts, len(self.z))).tolist()


def _style(net: AnimationNet, style: np.ndarray | None) -> torch.Tensor:
    vector = np.zeros(net.config.style_dim, np.float32) if style is None else np.asarray(style, np.float32)
    if vector.shape != (net.config.style_dim,):
        raise ValueError(f"a style is {net.config.style_dim} numbers, not {vector.shape}")
    return torch.from_numpy(vector)[None]


def _check_labels(net: AnimationNet, labels: np.ndarray) -> None:
    bad = labels[(labels < 0) | (labels >= net.config.labels)]
    if len(bad):
        raise ValueError(f"label id {int(bad[0])}: the network was built for ids 0-{net.config.labels - 1}")


@torch.no_grad()
def decode_labels(net: AnimationNet, labels: list[int], rest_label: int, style: np.ndarray | None = None,
                  speed: float = 1.0) -> Decoded:
    """Free-running: the network's own timing for the label sequence `labels`, scaled by `speed`."""
    if speed <= 0:
        raise ValueError(f"speed must be > 0, not {speed}")
    ids = np.asarray(labels, np.int64)
    if len(ids) == 0:
        raise ValueError("no labels to decode")
    _check_labels(net, ids)
    net.eval()
    s = _style(net, style)
    nxt = np.append(ids[1:], rest_label)
    z = torch.zeros(1, net.config.latent)
    tau, k = 0.0, 0
    out_z, out_label, out_tau = [z[0].numpy().copy()], [int(ids[0])], [0.0]
    min_step = 1.0 / MAX_SEGMENT_STEPS
    while True:
        _, pred = net(z, torch.tensor([tau]), torch.tensor([ids[k]]), torch.tensor([nxt[k]]), s)
        z = pred[:, :-1]
        step = speed * max(float(pred[0, -1]) - tau, min_step)
        tau += step
        if tau >= 1.0 - step / 2:  # nearer 1 than the step after would be: a prediction of 0.99 for 1 still ends
            k, tau = k + 1, 0.0
            if k == len(ids):
                break
        out_z.append(z[0].numpy().copy())
        out_label.append(int(ids[k]))
        out_tau.append(tau)
    return Decoded(np.stack(out_z), np.asarray(out_label), np.asarray(out_tau, np.float32))


@torch.no_grad()
def decode_script(net: AnimationNet, script: Script, style: np.ndarray | None = None,
                  start: np.ndarray | None = None) -> Decoded:
    """Forced timing: the script's labels and time-stamps, the latents fed back from the network's own
    predictions from `start` (default zeros)."""
    _check_labels(net, np.concatenate([script.label, script.next_label]))
    net.eval()
    s = _style(net, style)
    z = torch.zeros(1, net.config.latent) if start is None else torch.from_numpy(np.asarray(start, np.float32))[None]
    out = [z[0].numpy().copy()]
    for t in range(len(script.frames) - 1):
        _, pred = net(z, torch.tensor([float(script.timestamp[t])]), torch.tensor([int(script.label[t])]),
                      torch.tensor([int(script.next_label[t])]), s)
        z = pred[:, :-1]
        out.append(z[0].numpy().copy())
    return Decoded(np.stack(out), script.label.copy(), script.timestamp.astype(np.float32))
