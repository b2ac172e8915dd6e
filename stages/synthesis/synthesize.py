"""Latents to pictures: the vae's decode (ROI texture + PCA weights), the ROI pasted into the actor's texture,
the mesh posed by `posed_mesh`, rendered unlit (the texture carries the captured shading) through a calibrated
camera with the synthetic studio's OpenGL renderer. Arrays in, arrays out; `Synthesizer` holds the GL context.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calibration.camera import Camera
from calibration.poses import R_from_axis_angle, T_from_pose6
from stages.facemodel.posing import posed_mesh
from stages.roi.crop import roi_pixels

FEATHER = 0.12  # of the ROI's smaller side: the width of the blend between the decoded ROI and the actor's texture


def feather_mask(height: int, width: int, feather: float = FEATHER) -> np.ndarray:
    """(height, width) float32: 1 inside, falling smoothly to 0 at the border over `feather` of the smaller side."""
    ramp = max(feather * min(height, width), 1.0)
    rows = np.minimum(np.arange(height) + 0.5, height - np.arange(height) - 0.5) / ramp
    cols = np.minimum(np.arange(width) + 0.5, width - np.arange(width) - 0.5) / ramp
    m = np.clip(np.minimum(rows[:, None], cols[None, :]), 0, 1)
    return (m * m * (3 - 2 * m)).astype(np.float32)


def paste(base: np.ndarray, roi_texture: np.ndarray, roi: tuple[float, float, float, float],
          feather: float = FEATHER) -> np.ndarray:
    """The actor's texture (S, S, 3) with the ROI texture (s, s, 3) resized into facemodel's ROI, feathered."""
    import cv2

    row0, row1, col0, col1 = roi_pixels(roi, base.shape[0])
    patch = cv2.resize(np.ascontiguousarray(roi_texture, np.float32), (col1 - col0, row1 - row0),
                       interpolation=cv2.INTER_LINEAR)
    mask = feather_mask(row1 - row0, col1 - col0, feather)[..., None]
    out = base.astype(np.float32, copy=True)
    out[row0:row1, col0:col1] = mask * patch + (1 - mask) * out[row0:row1, col0:col1]
    return out


def actor_texture(textures: list[np.ndarray]) -> np.ndarray:
    """The actor's static texture: the per-texel median of some of the recording's dynamic textures."""
    return np.median(np.stack(textures), axis=0).astype(np.float32)


def frontal_camera(cameras: list[Camera], pose6: np.ndarray, up_model: np.ndarray, forward_model: np.ndarray) -> Camera:
    """The camera that looks most squarely at the face (its optical axis against the face's forward direction)."""
    forward = R_from_axis_angle(np.asarray(pose6[3:6], float)) @ forward_model
    axes = np.array([c.R[2] for c in cameras])  # each camera's optical axis in the world
    return cameras[int(np.argmin(axes @ forward))]


def orbit(camera: Camera, pose6: np.ndarray, centre_model: np.ndarray, up_model: np.ndarray, angle: float) -> Camera:
    """The camera moved `angle` radians around the face's vertical axis through centre_model (a turntable)."""
    import cv2

    T_world_face = T_from_pose6(np.asarray(pose6, float))
    axis = up_model / np.linalg.norm(up_model)
    R_turn = cv2.Rodrigues(axis * angle)[0]
    T_turn = np.eye(4)
    T_turn[:3, :3] = R_turn
    T_turn[:3, 3] = centre_model - R_turn @ centre_model
    T_cam_world = camera.T_cam_world @ T_world_face @ T_turn @ np.linalg.inv(T_world_face)
    return Camera(f"{camera.id}@{np.degrees(angle):.0f}", camera.width, camera.height, camera.K.copy(), camera.dist.copy(),
                  T_cam_world[:3, :3].copy(), T_cam_world[:3, 3].copy())


@dataclass
class Timing:
    """Seconds per part of the synthesis, summed over the frames made."""

    decode: float = 0.0
    paste: float = 0.0
    mesh: float = 0.0
    render: float = 0.0
    frames: int = 0
    first_frame: float | None = None  # from the call's start to the first frame rendered

    @property
    def total(self) -> float:
        return self.decode + self.paste + self.mesh + self.render


@dataclass
class Frames:
    images: np.ndarray  # (T, H, W, 3) uint8
    weights: np.ndarray  # (T, K) the decoded PCA weights
    roi_textures: np.ndarray  # (T, s, s, 3) float32
    timing: Timing = field(default_factory=Timing)


class Synthesizer:
    """Decoded latents to rendered frames of one camera (or a turntable of it)."""

    def __init__(self, decode: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], x0: np.ndarray, basis: np.ndarray,
                 faces: np.ndarray, uvs: np.ndarray, base_texture: np.ndarray, roi: tuple[float, float, float, float],
                 background: tuple[float, float, float] = (0.12, 0.12, 0.14)):
        self.decode, self.x0, self.basis, self.faces, self.uvs = decode, x0, basis, faces, uvs
        self.base, self.roi, self.background = base_texture.astype(np.float32), roi, background
        self.renderer = None
        self.mesh = None

    def _gl(self) -> None:
        from stages.capture.render import Material, Renderer

        if self.renderer is None:  # a GL context only where frames are rendered
            self.renderer = Renderer(supersample=1, light_weights=(0.0, 0.0))
            size = self.base.shape[0]
            self.mesh = self.renderer.mesh(self.faces, self.uvs, np.zeros((size, size, 3), np.uint8),
                                           Material(ambient=1.0, specular=0.0), len(self.x0), anisotropy=4.0)
            # the mesh's vertex buffer is (position, normal) per vertex; unlit, the normals never matter, so
            # positions are written straight in and Mesh.update's normals (a third of a frame's time) are skipped
            self.vertex_data = np.zeros((len(self.x0), 6), np.float32)

    def frames(self, latents: np.ndarray, cameras: list[Camera], poses: np.ndarray) -> Frames:
        """Latents (T, L), one camera per frame, head poses (T, 6) pose6 T_world_face: the rendered frames."""
        timing = Timing()
        start = time.perf_counter()
        t0 = start
        roi_textures, weights = self.decode(np.asarray(latents, np.float32))
        timing.decode = time.perf_counter() - t0
        self._gl()
        images = []
        for k in range(len(latents)):
            t0 = time.perf_counter()
            texture = paste(self.base, roi_textures[k], self.roi)
            t1 = time.perf_counter()
            self.vertex_data[:, :3] = posed_mesh(self.x0, self.basis, poses[k], weights[k])
            self.mesh.vbo.write(self.vertex_data.tobytes())
            t2 = time.perf_counter()
            self.mesh.set_texture((np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8))
            image = self.renderer.render(cameras[k], [self.mesh], self.background)
            images.append((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
            t3 = time.perf_counter()
            timing.paste += t1 - t0
            timing.mesh += t2 - t1
            timing.render += t3 - t2
            if timing.first_frame is None:
                timing.first_frame = t3 - start
        timing.frames = len(images)
        return Frames(np.stack(images), np.asarray(weights), np.asarray(roi_textures), timing)
