"""The animation network's training data, from annotated sequences and per-frame latents: arrays only.

A sequence's *script* is its segments (start, end, label id), contiguous, with the unannotated rest around it
(up to `context` frames each side, never into another sequence) and any gap inside it given the rest label.
Frame by frame a script gives the current label, the next segment's label (the rest label after the last) and
the time-stamp: (t - a) / n in the segment [a, a + n) that holds frame t, so 0 on its first frame. A training
step goes from frame t to t + 1: input (z_t, tau_t, label_t, next_t, style), target (z_{t+1}, (t + 1 - a) / n),
whose time-stamp reaches 1 exactly where the next frame opens a new segment: the decoder's cue to move on. A training
window chains K such steps, the network's own latent fed back after the first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Script:
    """Per frame of one sequence (T frames): take frame, current label, next label, time-stamp, target time-stamp."""

    frames: np.ndarray  # (T,) int, frames of the take
    label: np.ndarray  # (T,) int
    next_label: np.ndarray  # (T,) int
    timestamp: np.ndarray  # (T,) float in [0, 1)
    target_timestamp: np.ndarray  # (T,) float in (0, 1]: the time-stamp the step from this frame predicts

    @classmethod
    def from_segments(cls, segments: list[tuple[int, int, int]], rest_label: int) -> Script:
        """Contiguous segments (start, end, label) to the per-frame arrays."""
        starts = np.array([s for s, _, _ in segments])
        ends = np.array([e for _, e, _ in segments])
        labels = np.array([lab for _, _, lab in segments])
        if (ends <= starts).any() or (starts[1:] != ends[:-1]).any():
            raise ValueError(f"segments must be contiguous and non-empty: {segments}")
        lengths = ends - starts
        seg = np.repeat(np.arange(len(segments)), lengths)
        frames = np.arange(starts[0], ends[-1])
        offset = frames - starts[seg]
        nxt = np.append(labels[1:], rest_label)
        return cls(frames, labels[seg], nxt[seg], offset / lengths[seg], (offset + 1) / lengths[seg])

    @property
    def segment_starts(self) -> np.ndarray:
        """Indices (into the script) of the frames that open a segment."""
        return np.flatnonzero(self.timestamp == 0)

    def segments(self) -> list[tuple[int, int, int]]:
        """The script's segments (start, end, label), in take frames."""
        starts = self.segment_starts
        ends = np.append(starts[1:], len(self.frames))
        return [(int(self.frames[a]), int(self.frames[b - 1]) + 1, int(self.label[a])) for a, b in zip(starts, ends)]


def padded_segments(segments: list[tuple[int, int, int]], annotated: np.ndarray, context: int,
                    rest_label: int) -> list[tuple[int, int, int]]:
    """A sequence's segments with its gaps and up to `context` rest frames each side given `rest_label`;
    the padding stops at frames another sequence annotates (`annotated`: the take's (frames,) bool) and at the take."""
    segments = sorted(segments)
    out: list[tuple[int, int, int]] = []
    start, end = segments[0][0], segments[-1][1]
    before = start
    while before > max(0, start - context) and not annotated[before - 1]:
        before -= 1
    if before < start:
        out.append((before, start, rest_label))
    for s, e, lab in segments:
        if out and out[-1][1] < s:
            out.append((out[-1][1], s, rest_label))
        out.append((s, e, lab))
    after = end
    while after < min(len(annotated), end + context) and not annotated[after]:
        after += 1
    if after > end:
        out.append((end, after, rest_label))
    return out


def label_script(labels: list[int], durations: list[int], rest_label: int) -> Script:
    """The script of a bare label sequence with given durations (frames per label)."""
    bounds = np.concatenate([[0], np.cumsum(durations)])
    return Script.from_segments([(int(a), int(b), lab) for a, b, lab in zip(bounds[:-1], bounds[1:], labels)], rest_label)


def split_sequences(kinds: list[str], labels: list[set[int]], fraction: float, seed: int) -> np.ndarray:
    """(S,) bool, True for the test sequences: up to `fraction` of each kind, drawn in a seeded order, of those
    whose labels all stay in training (a held-out label's embedding would never train). A kind of two or more
    sequences none of which qualifies (a small recording) still gives one, its first in that order."""
    rng = np.random.default_rng(seed)
    test = np.zeros(len(kinds), bool)
    for kind in sorted(set(kinds)):
        members = [i for i, k in enumerate(kinds) if k == kind]
        if len(members) < 2:
            continue
        want = max(1, int(round(fraction * len(members))))
        order = rng.permutation(members)
        for i in order:
            if want == 0:
                break
            trained = set().union(*(labels[j] for j in range(len(kinds)) if not test[j] and j != i))
            if labels[i] <= trained:
                test[i] = True
                want -= 1
        if not test[members].any():
            test[order[0]] = True
    return test


@dataclass(frozen=True)
class Steps:
    """Training windows (rows) of many scripts: K consecutive steps from frame t, the latent given at t only.

    The network is run K steps from z_t, fed its own predicted latent after the first (as decoding does), with
    the script's labels and time-stamps; K = 1 is one-step (teacher-forced) training."""

    z: np.ndarray  # (N, L) normalised latent at t
    timestamp: np.ndarray  # (N, K) at t .. t + K - 1
    label: np.ndarray  # (N, K)
    next_label: np.ndarray  # (N, K)
    style: np.ndarray  # (N,) style id (-1: none, the zero style)
    target_z: np.ndarray  # (N, K, L) at t + 1 .. t + K
    target_timestamp: np.ndarray  # (N, K)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The fields in the order AnimationTask's batches hold them."""
        return (self.z, self.timestamp, self.label, self.next_label, self.style, self.target_z, self.target_timestamp)


def steps(scripts: list[Script], latents: list[np.ndarray], style_ids: list[int], window: int = 1) -> Steps:
    """Every window of `window` steps (t -> t + 1 .. t + window) inside each script; latents[i] is script i's (T, L)
    normalised latents. A script of `window` frames or fewer gives none."""
    if window < 1:
        raise ValueError(f"a training window is >= 1 steps, not {window}")
    z, ts, lab, nxt, sty, tz, tts = ([] for _ in range(7))
    for script, lat, sid in zip(scripts, latents, style_ids):
        n = len(script.frames) - window  # window starts
        if n <= 0:
            continue
        at = np.arange(n)[:, None] + np.arange(window)[None, :]  # (n, K) the input frame of each step
        z.append(lat[:n])
        tz.append(lat[at + 1])
        ts.append(script.timestamp[at])
        tts.append(script.target_timestamp[at])
        lab.append(script.label[at])
        nxt.append(script.next_label[at])
        sty.append(np.full(n, sid))
    if not z:
        dim = latents[0].shape[1] if latents else 0
        return Steps(np.zeros((0, dim), np.float32), np.zeros((0, window), np.float32), np.zeros((0, window), np.int64),
                     np.zeros((0, window), np.int64), np.zeros(0, np.int64), np.zeros((0, window, dim), np.float32),
                     np.zeros((0, window), np.float32))
    return Steps(np.concatenate(z).astype(np.float32), np.concatenate(ts).astype(np.float32),
                 np.concatenate(lab).astype(np.int64), np.concatenate(nxt).astype(np.int64),
                 np.concatenate(sty).astype(np.int64), np.concatenate(tz).astype(np.float32),
                 np.concatenate(tts).astype(np.float32))


@dataclass(frozen=True)
class LatentNormalisation:
    """Per-dimension mean and deviation of the latents: the network works on zero mean, unit deviation."""

    mean: np.ndarray  # (L,)
    std: np.ndarray  # (L,)

    @classmethod
    def fit(cls, z: np.ndarray, floor: float = 1e-6) -> LatentNormalisation:
        return cls(z.mean(axis=0), np.maximum(z.std(axis=0), floor))

    def apply(self, z: np.ndarray) -> np.ndarray:
        return ((z - self.mean) / self.std).astype(np.float32)

    def invert(self, zn: np.ndarray) -> np.ndarray:
        return (zn * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> LatentNormalisation:
        return cls(np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32))


@dataclass(frozen=True)
class Corpus:
    """Every usable annotated sequence as a script with its latents (raw, the vae's space)."""

    ids: list[str]
    kinds: list[str]
    takes: list[str]
    scripts: list[Script]
    latents: list[np.ndarray]  # (T_i, L) per script
    skipped: list[str]  # sequences left out: frames without a latent


def assemble(sequences: list, annotated: dict[str, np.ndarray], take_frames: dict[str, int], latent_take: np.ndarray,
             latent_frame: np.ndarray, mu: np.ndarray, context: int, rest_label: int) -> Corpus:
    """Scripts of `sequences` (objects with id, take, kind, segments) padded with rest (`annotated`: per take the
    (frames,) bool of frames any sequence annotates), joined with the latent table (take, frame, mu).

    Raises ValueError where latents and annotations disagree on a take's frames (another recording's)."""
    lookup: dict[str, np.ndarray] = {}
    for take, frames in take_frames.items():
        mine = latent_take == take
        if not mine.any():
            raise ValueError(f"take {take!r} is annotated ({frames} frames) but has no latents: latents and "
                             "annotations come from different recordings, or the take was never textured")
        last = int(latent_frame[mine].max())
        if last >= frames:
            raise ValueError(f"take {take!r}: the latents reach frame {last}, the annotations say the take has {frames} "
                             "frames: latents and annotations come from different recordings")
        row = np.full(frames, -1)
        row[latent_frame[mine]] = np.flatnonzero(mine)
        lookup[take] = row
    ids, kinds, takes, scripts, latents, skipped = [], [], [], [], [], []
    for q in sequences:
        script = Script.from_segments(padded_segments(list(q.segments), annotated[q.take], context, rest_label),
                                      rest_label)
        r = lookup[q.take][script.frames]
        if (r < 0).any():
            skipped.append(q.id)
            continue
        ids.append(q.id)
        kinds.append(q.kind)
        takes.append(q.take)
        scripts.append(script)
        latents.append(mu[r])
    return Corpus(ids, kinds, takes, scripts, latents, skipped)
