"""Latents to pictures: the vae's decode (ROI texture + PCA weights), the ROI pasted into the actor's texture,
the mesh posed by `posed_mesh`, rendered unlit (the texture carries the captured shading) through a calibrated
camera with the synthetic studio's OpenGL renderer. Arrays in, arrays out; `Synthesizer` holds the GL context.
The paste, the frontal camera and the unlit renderer live in stages/compositing.py (the vae's report shares them)
and are still importable from here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calibration.camera import Camera
from calibration.poses import T_from_pose6
from stages.capture.render import one_blas_thread
from stages.compositing import FEATHER, feather_mask, frontal_camera, paste, unlit_mesh, unlit_renderer  # noqa: F401
from stages.facemodel.posing import posed_mesh


def actor_texture(textures: list[np.ndarray]) -> np.ndarray:
    """The actor's static texture: the per-texel median of some of the recording's dynamic textures."""
    return np.median(np.stack(textures), axis=0).astype(np.float32)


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
        if self.renderer is None:  # a GL context only where frames are rendered
            self.renderer = unlit_renderer()
            self.mesh = unlit_mesh(self.renderer, self.faces, self.uvs, self.base.shape[0], len(self.x0))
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
        with one_blas_thread():
            for k in range(len(latents)):
                images.append(self._frame(roi_textures[k], weights[k], cameras[k], poses[k], timing))
                if timing.first_frame is None:
                    timing.first_frame = time.perf_counter() - start
        timing.frames = len(images)
        return Frames(np.stack(images), np.asarray(weights), np.asarray(roi_textures), timing)

    def _frame(self, roi_texture: np.ndarray, weights: np.ndarray, camera: Camera, pose6: np.ndarray,
               timing: Timing) -> np.ndarray:
        t0 = time.perf_counter()
        texture = paste(self.base, roi_texture, self.roi)
        t1 = time.perf_counter()
        self.vertex_data[:, :3] = posed_mesh(self.x0, self.basis, pose6, weights)
        self.mesh.vbo.write(self.vertex_data.tobytes())
        t2 = time.perf_counter()
        self.mesh.set_texture((np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8))
        image = (np.clip(self.renderer.render(camera, [self.mesh], self.background), 0, 1) * 255 + 0.5).astype(np.uint8)
        t3 = time.perf_counter()
        timing.paste += t1 - t0
        timing.mesh += t2 - t1
        timing.render += t3 - t2
        return image
