"""The full objective's level taken, in part, from the landmarks: a complementary filter over a recording's frames.

E_img follows the face from frame to frame more closely than the landmarks do, but its optimum sits off the truth by
a shift that is the same in every frame and every take (on the demo 0.17 of its 0.19 mm on the vertices: what the
images do that the term does not model, docs/stages/track.md, session 29). Each frame's landmark fit, the full
solve's start, is noisier from frame to frame and shifted its own way (the predictor's bias per camera and point).
So the tracks keep the full solve's motion and move its level towards the landmarks': a share of the mean, over the
frames, of the full solve's pose relative to the landmark fit's (in the model's frame) and of its weights minus the
fit's is taken off every frame (half, by default: two estimates of the level, each shifted its own way).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np

from calibration.poses import T_from_pose6, pose6_from_T, transform_points
from stages.facemodel.posing import deformed

from .artifact import TakeTrack


def level_offset(tracks: list[TakeTrack]) -> tuple[np.ndarray, np.ndarray]:
    """(pose6 (6,), b (K,)): the mean of the full solve against each frame's landmark fit over the tracks' frames
    that were solved (not interpolated): T_landmarks^-1 T_full as a pose6 (a transform in the model's frame; the
    offsets are a fraction of a millimetre and a degree, where the mean of pose6 vectors is their composition's),
    and b - b_landmarks."""
    pose_full = np.concatenate([t.pose[t.tracked & ~t.interpolated] for t in tracks])
    pose_landmarks = np.concatenate([t.pose_landmarks[t.tracked & ~t.interpolated] for t in tracks])
    b_delta = np.concatenate([(t.b - t.b_landmarks)[t.tracked & ~t.interpolated] for t in tracks])
    if not len(pose_full):
        return np.zeros(6), np.zeros(tracks[0].b.shape[1])
    relative = np.linalg.inv(T_from_pose6(pose_landmarks)) @ T_from_pose6(pose_full)
    return pose6_from_T(relative).mean(axis=0), b_delta.mean(axis=0)


def apply_level(track: TakeTrack, offset: tuple[np.ndarray, np.ndarray]) -> TakeTrack:
    """The track with level_offset's offset taken off every tracked frame: pose T_full T_offset^-1, b - b_offset
    (the landmark fits and the other arrays as they are)."""
    pose6, b_offset = offset
    pose, b = track.pose.copy(), track.b.copy()
    on = track.tracked
    pose[on] = pose6_from_T(T_from_pose6(track.pose[on]) @ np.linalg.inv(T_from_pose6(pose6)))
    b[on] = track.b[on] - b_offset
    return replace(track, pose=pose, b=b)


def level_tracks(tracks: dict[str, TakeTrack], per: Literal["recording", "take"], share: float = 1.0
                 ) -> tuple[dict[str, TakeTrack], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Each take's track levelled, and the offset taken off it: `share` of the mean offset (1: the landmarks' level,
    0.5: halfway between theirs and the full solve's), one over the whole recording or one per take."""
    groups = [list(tracks)] if per == "recording" else [[take] for take in tracks]
    levelled, offsets = {}, {}
    for group in groups:
        pose6, b = level_offset([tracks[take] for take in group])
        offset = (share * pose6, share * b)  # the offsets are small: a share of the pose6 is that share of its motion
        for take in group:
            levelled[take], offsets[take] = apply_level(tracks[take], offset), offset
    return levelled, offsets


def level_metrics(offsets: dict[str, tuple[np.ndarray, np.ndarray]], x0: np.ndarray, basis: np.ndarray
                  ) -> dict[str, float]:
    """The offsets' size, RMS over the takes: level_trans_mm and level_rot_deg of the pose, level_shift_mm the RMS
    motion of the model's vertices (pose and weights together, in the model's frame) that the level takes off."""
    pose = np.array([o[0] for o in offsets.values()])
    shift = [transform_points(T_from_pose6(o[0]), deformed(x0, basis, o[1])) - x0 for o in offsets.values()]
    return {"level_trans_mm": float(np.sqrt(np.mean((pose[:, :3] ** 2).sum(1)))) * 1000,
            "level_rot_deg": float(np.degrees(np.sqrt(np.mean((pose[:, 3:] ** 2).sum(1))))),
            "level_shift_mm": float(np.sqrt(np.mean([(s ** 2).sum(1).mean() for s in shift]))) * 1000}
