"""The synthetic actor's performance: German weather words and expression performances, frame by frame.

Words become DISC phonemes (a small hand-written lexicon), phonemes become visemes (the label table),
and visemes become face rig controls blended with Cohen-Massaro dominance functions, so each viseme's
shape depends on its neighbours (coarticulation). Each sequence gets its own style (articulation
strength, speed, smile with or without teeth), timings jitter, and the head moves slightly. The eyes
blink every few seconds and the gaze jumps between fixations (`eye_motion`); the synthetic actor's eyes
are painted, so only the texture can show them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict

from stages.labels import LabelTable

from .face_rig import CONTROLS

# Weather-forecast vocabulary in CELEX DISC (one character per phoneme).
LEXICON = {
    "Regen": "reg@n", "Sonne": "zOn@", "Wolken": "vOlk@n", "Wind": "vInt", "morgen": "mOrg@n",
    "Temperatur": "tEmp@ratur", "Italien": "Italj@n", "Schnee": "Sne", "Gewitter": "g@vIt@r", "Nebel": "neb@l",
    "Grad": "grat", "Sturm": "StUrm", "Wetter": "vEt@r", "Luft": "lUft", "Süden": "zyd@n", "Osten": "Ost@n",
}

# Face rig controls at the peak of each viseme and expression.
VISEME_SHAPES: dict[str, dict[str, float]] = {
    "P": {"lip_press": 1.0},
    "T": {"jaw_open": 0.15, "tongue_up": 0.8, "lip_stretch": 0.2},
    "-": {"jaw_open": 0.3},
    "L": {"jaw_open": 0.3, "tongue_up": 1.0},
    "F": {"lower_lip_tuck": 1.0, "upper_lip_raise": 0.3},
    "I": {"lip_stretch": 0.8, "jaw_open": 0.15, "upper_lip_raise": 0.2},
    "E": {"lip_stretch": 0.5, "jaw_open": 0.35},
    "A": {"jaw_open": 0.9, "lip_stretch": 0.1},
    "O": {"jaw_open": 0.5, "lip_round": 0.6},
    "U": {"lip_round": 1.0, "jaw_open": 0.15},
    "R": {"jaw_open": 0.25, "lip_round": 0.2},
    "S": {"jaw_open": 0.08, "lip_stretch": 0.4, "upper_lip_raise": 0.3, "lower_lip_down": 0.3},
    "$": {"lip_round": 0.6, "jaw_open": 0.12, "upper_lip_raise": 0.2},
}
# How strongly a viseme holds its shape against its neighbours: lips must close for P, F, U.
DOMINANCE = {"P": 3.0, "F": 2.5, "U": 2.0, "O": 1.6, "$": 1.6, "A": 1.3, "E": 1.0, "I": 1.2, "S": 1.0,
             "T": 0.6, "L": 0.8, "R": 0.5, "-": 0.35}
EXPRESSION_SHAPES: dict[str, dict[str, float]] = {
    "openmouth": {"jaw_open": 1.0},
    "sad": {"frown": 1.0, "brow_inner_up": 0.9, "lip_press": 0.2},
    "smile": {"smile_left": 1.0, "smile_right": 1.0},
    "disgust": {"nose_wrinkle": 1.0, "brow_down": 0.8, "upper_lip_raise": 0.7, "frown": 0.3},
    "blowcheeks": {"cheek_puff": 1.0, "lip_press": 0.7},
    "idle": {},
}
VOWELS = set("aeiouyIEOUY&Q@")

# The procedural face rig's controls on an ARKit-style face rig (ICT-FaceKit and most production rigs).
ARKIT_CONTROLS: dict[str, dict[str, float]] = {
    "jaw_open": {"jawOpen": 1.0},
    "lip_round": {"mouthFunnel": 0.7, "mouthPucker": 0.5},
    "lip_press": {"mouthPress_L": 1.0, "mouthPress_R": 1.0},
    "lip_stretch": {"mouthStretch_L": 1.0, "mouthStretch_R": 1.0},
    "smile_left": {"mouthSmile_L": 1.0},
    "smile_right": {"mouthSmile_R": 1.0},
    "upper_lip_raise": {"mouthUpperUp_L": 1.0, "mouthUpperUp_R": 1.0},
    "lower_lip_tuck": {"mouthRollLower": 1.0},
    "lower_lip_down": {"mouthLowerDown_L": 1.0, "mouthLowerDown_R": 1.0},
    "frown": {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0},
    "cheek_puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
    "brow_inner_up": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0},
    "brow_outer_up": {"browOuterUp_L": 1.0, "browOuterUp_R": 1.0},
    "brow_down": {"browDown_L": 1.0, "browDown_R": 1.0},
    "nose_wrinkle": {"noseSneer_L": 1.0, "noseSneer_R": 1.0},
    "tongue_up": {},
}


class ScriptSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fps: float = 25.0
    speech_takes: int = 1
    words_per_take: int = 4
    expression_takes: list[list[str]] = [["smile", "sad"]]
    rest_frames: tuple[int, int] = (4, 8)
    head_motion_deg: float = 3.0
    head_motion_m: float = 0.004
    blink_interval_s: tuple[float, float] = (1.5, 4.0)
    fixation_s: tuple[float, float] = (0.5, 1.6)


@dataclass
class Segment:
    tier: str  # phonemes | words | expressions
    start: int  # first frame
    end: int  # one past the last frame
    label: str
    sequence: str


@dataclass
class Take:
    name: str
    weights: np.ndarray  # (T, len(CONTROLS))
    pose: np.ndarray  # (T, 6) pose6 of the face frame in the world: translation (m), axis-angle (rad)
    segments: list[Segment] = field(default_factory=list)
    sequences: list[dict] = field(default_factory=list)
    eyes: np.ndarray | None = None  # (T, 3): lid closure in [0, 1], gaze x and y (m, in the face plane)

    @property
    def frames(self) -> int:
        return len(self.weights)


def _shape_vector(shape: dict[str, float]) -> np.ndarray:
    return np.array([shape.get(c, 0.0) for c in CONTROLS])


def _coarticulate(phonemes: list[tuple[str, float, float]], table: LabelTable, frames: np.ndarray,
                  strength: float) -> np.ndarray:
    """Dominance-weighted blend of viseme shapes: w(t) = sum D_k(t) T_k / (sum D_k(t) + D_rest)."""
    p2v = table.phoneme_to_viseme
    shapes = np.stack([_shape_vector(VISEME_SHAPES[p2v[p]]) for p, _, _ in phonemes]) * strength
    centres = np.array([(s + e) / 2 for _, s, e in phonemes])
    widths = np.array([max(e - s, 1.0) for _, s, e in phonemes])
    alpha = np.array([DOMINANCE[p2v[p]] for p, _, _ in phonemes])
    dist = np.abs(frames[:, None] - centres[None, :]) / widths[None, :]
    dominance = alpha[None, :] * np.exp(-1.4 * dist**1.3)
    start, end = phonemes[0][1], phonemes[-1][2]
    outside = np.maximum(start - frames, frames - end).clip(min=0)
    rest = 0.02 + 0.6 * (1 - np.exp(-outside / 2.0))
    return dominance @ shapes / (dominance.sum(1, keepdims=True) + rest[:, None])


def _phoneme_frames(word: str, rng: np.random.Generator, speed: float) -> list[int]:
    return [max(1, int(round((3.4 if p in VOWELS else 2.3) * speed * rng.uniform(0.8, 1.25)))) for p in LEXICON[word]]


def _head_motion(frames: int, fps: float, spec: ScriptSpec, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(frames) / fps
    pose = np.zeros((frames, 6))
    for k in range(6):
        amp = spec.head_motion_m if k < 3 else np.radians(spec.head_motion_deg) * (0.5 if k == 5 else 1.0)
        f1, f2 = rng.uniform(0.08, 0.25), rng.uniform(0.3, 0.6)
        p1, p2 = rng.uniform(0, 2 * np.pi, 2)
        pose[:, k] = amp * (0.75 * np.sin(2 * np.pi * f1 * t + p1) + 0.25 * np.sin(2 * np.pi * f2 * t + p2))
    return pose


def _speech_take(name: str, words: list[str], spec: ScriptSpec, table: LabelTable, rng: np.random.Generator) -> Take:
    segments, sequences, plan = [], [], []
    cursor = int(rng.integers(*spec.rest_frames))
    for index, word in enumerate(words):
        style = {"strength": float(rng.uniform(0.75, 1.2)), "speed": float(rng.uniform(0.85, 1.15))}
        seq = f"{name}/{index:02d}"
        durations = _phoneme_frames(word, rng, style["speed"])
        phonemes, start = [], cursor
        for p, d in zip(LEXICON[word], durations):
            phonemes.append((p, float(cursor), float(cursor + d)))
            segments.append(Segment("phonemes", cursor, cursor + d, p, seq))
            cursor += d
        segments.append(Segment("words", start, cursor, word, seq))
        sequences.append({"id": seq, "kind": "word", "text": word, "start": start, "end": cursor, "style": style})
        plan.append((phonemes, style["strength"]))
        cursor += int(rng.integers(*spec.rest_frames))
    frames = np.arange(cursor, dtype=float)
    weights = np.zeros((cursor, len(CONTROLS)))
    for phonemes, strength in plan:
        weights += _coarticulate(phonemes, table, frames, strength)
    return Take(name, weights, _head_motion(cursor, spec.fps, spec, rng), segments, sequences)


def _expression_take(name: str, expressions: list[str], spec: ScriptSpec, rng: np.random.Generator) -> Take:
    segments, sequences, envelopes = [], [], []
    cursor = int(rng.integers(*spec.rest_frames))
    for index, expr in enumerate(expressions):
        ramp, hold = int(rng.integers(5, 8)), int(rng.integers(10, 18))
        shape = dict(EXPRESSION_SHAPES[expr])
        style = {"strength": float(rng.uniform(0.8, 1.1))}
        if expr == "smile":
            style["teeth"] = bool(rng.integers(0, 2))
            if style["teeth"]:
                shape.update(upper_lip_raise=0.8, jaw_open=0.15, lower_lip_down=0.4)
        seq = f"{name}/{index:02d}"
        start, end = cursor, cursor + 2 * ramp + hold
        segments.append(Segment("expressions", start, end, f"<{expr}>", seq))
        sequences.append({"id": seq, "kind": "expression", "text": expr, "start": start, "end": end, "style": style})
        envelopes.append((start, ramp, hold, _shape_vector(shape) * style["strength"]))
        cursor = end + int(rng.integers(*spec.rest_frames))
    t = np.arange(cursor, dtype=float)
    weights = np.zeros((cursor, len(CONTROLS)))
    for start, ramp, hold, shape in envelopes:
        rise = np.clip((t - start) / ramp, 0, 1)
        fall = np.clip((start + 2 * ramp + hold - t) / ramp, 0, 1)
        env = np.minimum(rise, fall)
        weights += (env * env * (3 - 2 * env))[:, None] * shape[None, :]
    return Take(name, weights, _head_motion(cursor, spec.fps, spec, rng), segments, sequences)


# A blink's lid closure, frame by frame at 25 fps (closing fast, opening slower), and the gaze range.
BLINK_PROFILE = np.array([0.45, 1.0, 1.0, 0.7, 0.4, 0.15])
GAZE_RANGE_M = (0.0035, 0.0015)


def eye_motion(frames: int, fps: float, spec: ScriptSpec, rng: np.random.Generator) -> np.ndarray:
    """(frames, 3): lid closure (blinks at random intervals) and gaze x, y (fixations joined by 2-frame saccades)."""
    eyes = np.zeros((frames, 3))
    profile = np.interp(np.arange(0, len(BLINK_PROFILE), 25.0 / fps), np.arange(len(BLINK_PROFILE)), BLINK_PROFILE)
    t = rng.uniform(0.2, spec.blink_interval_s[1]) * fps
    while t < frames:
        start = int(t)
        span = min(len(profile), frames - start)
        eyes[start:start + span, 0] = profile[:span]
        t += rng.uniform(*spec.blink_interval_s) * fps
    t, gaze = 0, np.zeros(2)
    while t < frames:
        nxt = rng.uniform(-1, 1, 2) * GAZE_RANGE_M
        ramp = np.linspace(0, 1, 3)[1:, None]
        end = min(frames, t + int(rng.uniform(*spec.fixation_s) * fps))
        steps = gaze + ramp * (nxt - gaze)
        eyes[t:end, 1:] = nxt
        eyes[t:min(end, t + 2), 1:] = steps[:min(end, t + 2) - t]
        gaze, t = nxt, end
    return eyes


def build_script(spec: ScriptSpec, table: LabelTable, rng: np.random.Generator,
                 eye_rng: np.random.Generator | None = None) -> list[Take]:
    """Speech takes cycle through the lexicon so every word is spoken; then the expression takes. The eyes
    draw from their own generator (eye_rng), so adding them changed nothing else of a seeded recording."""
    vocabulary = list(LEXICON)
    order = list(rng.permutation(len(vocabulary)))
    takes = []
    for i in range(spec.speech_takes):
        words = [vocabulary[order[(i * spec.words_per_take + k) % len(vocabulary)]] for k in range(spec.words_per_take)]
        takes.append(_speech_take(f"speech{i + 1:02d}", words, spec, table, rng))
    for j, expressions in enumerate(spec.expression_takes):
        takes.append(_expression_take(f"expressions{j + 1:02d}", expressions, spec, rng))
    eye_rng = eye_rng if eye_rng is not None else np.random.default_rng(0)
    for take in takes:
        take.eyes = eye_motion(take.frames, spec.fps, spec, eye_rng)
    return takes


def frame_labels(take: Take, table: LabelTable) -> tuple[np.ndarray, list[str]]:
    """Per frame: the label id (visemes from phonemes, expressions) or -1, and the sequence id or ''."""
    labels = np.full(take.frames, -1, dtype=np.int64)
    seqs = np.full(take.frames, "", dtype=object)
    p2v = table.phoneme_to_viseme
    for seg in take.segments:
        if seg.tier == "phonemes":
            labels[seg.start:seg.end] = table.label_id(p2v[seg.label])
        elif seg.tier == "expressions":
            labels[seg.start:seg.end] = table.label_id(seg.label)
        else:
            continue
        seqs[seg.start:seg.end] = seg.sequence
    return labels, list(seqs)
