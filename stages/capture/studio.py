"""The synthetic studio's camera rig: pairs of cameras in rings (low, eye level, high), after the paper.

Every camera has its own intrinsics with real lens distortion (OpenCV's k1 k2 p1 p2, k3 = 0) and its
own colour gains. Conventions (docs/conventions.md): OpenCV cameras (x right, y down, z forward),
world-to-camera R, t, pixel centres at integer coordinates, metres; the world frame is the face frame
at head pose zero (x to the actor's left, y up, z out of the face).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict

from calibration.camera import Camera


class RingSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    elevation_deg: float
    azimuths_deg: list[float]


class CameraRigSpec(BaseModel):
    """The studio's cameras: rings of camera pairs around the actor."""

    model_config = ConfigDict(extra="forbid")
    rings: list[RingSpec]
    distance: float = 1.0  # metres from the head centre
    baseline: float = 0.12  # metres between the two cameras of a pair
    width: int = 320
    height: int = 240
    focal_px: float = 700.0
    focal_jitter: float = 0.03
    centre_jitter_px: float = 4.0
    k1_range: tuple[float, float] = (-0.18, 0.06)
    k2_range: tuple[float, float] = (-0.05, 0.12)
    tangential: float = 0.0015
    gain_jitter: float = 0.05


WORLD_UP = np.array([0.0, 1.0, 0.0])
ACTOR_CENTRE = np.array([0.0, 0.0, 0.02])  # where the cameras look: just in front of the head's centre


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray = WORLD_UP) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera R, t of an OpenCV camera at `centre` looking at `target`, image up along `up`."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ centre


def make_camera_rig(spec: CameraRigSpec, rng: np.random.Generator, target: np.ndarray = ACTOR_CENTRE) -> list[Camera]:
    """The cameras of `spec`, each pair looking at `target`, their intrinsics and gains drawn from `rng`."""
    cameras = []
    for ring in spec.rings:
        name = "eye" if ring.elevation_deg == 0 else ("high" if ring.elevation_deg > 0 else "low")
        for az in ring.azimuths_deg:
            el, a = np.radians(ring.elevation_deg), np.radians(az)
            direction = np.array([np.cos(el) * np.sin(a), np.sin(el), np.cos(el) * np.cos(a)])
            tangent = np.array([np.cos(a), 0.0, -np.sin(a)])
            for side, letter in ((-1, "l"), (1, "r")):
                centre = target + spec.distance * direction + side * spec.baseline / 2 * tangent
                R, t = look_at(centre, target)
                f = spec.focal_px * (1 + rng.uniform(-spec.focal_jitter, spec.focal_jitter))
                K = np.array([[f * (1 + rng.uniform(-0.002, 0.002)), 0,
                               (spec.width - 1) / 2 + rng.uniform(-1, 1) * spec.centre_jitter_px],
                              [0, f, (spec.height - 1) / 2 + rng.uniform(-1, 1) * spec.centre_jitter_px],
                              [0, 0, 1]])
                dist = np.array([rng.uniform(*spec.k1_range), rng.uniform(*spec.k2_range),
                                 rng.uniform(-1, 1) * spec.tangential, rng.uniform(-1, 1) * spec.tangential, 0.0])
                gain = 1 + rng.uniform(-spec.gain_jitter, spec.gain_jitter, 3)
                cam_id = f"{name}_{'m' if az < 0 else 'p'}{abs(az):03.0f}_{letter}"
                cameras.append(Camera(cam_id, spec.width, spec.height, K, dist, R, t, gain))
    return cameras
