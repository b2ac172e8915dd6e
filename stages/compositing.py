"""The decoded ROI put back on the face: the feathered paste into a full texture, the face's axes, the camera that
faces it most squarely, and the unlit renderer of the textured mesh (the texture carries the captured shading).

Shared by synthesis (stages/synthesis: `facestudio animate`, preview) and the vae's report (the decoded texture
pasted into the frame's own texture and rendered beside the recorded frame). They live here, not in
stages/synthesis, so that the vae's code digest holds only what its report uses: a change to synthesis's clip
machinery never retrains the vae.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from calibration.camera import Camera
from calibration.poses import R_from_axis_angle
from stages.roi.crop import roi_pixels

if TYPE_CHECKING:
    from stages.capture.render import Mesh, Renderer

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


def face_axes(x0: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The face's centre, up and forward directions in the model frame, from its 68 landmarks' vertices."""
    lm = x0[landmarks]
    up = lm[27] - lm[8]  # chin to the bridge of the nose
    up /= np.linalg.norm(up)
    forward = lm[30] - lm[[36, 45, 48, 54]].mean(axis=0)  # the nose tip stands out of the face
    forward -= up * (forward @ up)
    return lm.mean(axis=0), up, forward / np.linalg.norm(forward)


def frontal_camera(cameras: list[Camera], pose6: np.ndarray, up_model: np.ndarray, forward_model: np.ndarray) -> Camera:
    """The camera that looks most squarely at the face (its optical axis against the face's forward direction)."""
    forward = R_from_axis_angle(np.asarray(pose6[3:6], float)) @ forward_model
    axes = np.array([c.R[2] for c in cameras])  # each camera's optical axis in the world
    return cameras[int(np.argmin(axes @ forward))]


def unlit_renderer() -> Renderer:
    """The synthetic studio's OpenGL renderer (EGL; Mesa llvmpipe without a GPU) without lights or supersampling.
    Raises where no EGL context can be made."""
    from stages.capture.render import Renderer

    return Renderer(supersample=1, light_weights=(0.0, 0.0))


def unlit_mesh(renderer: Renderer, faces: np.ndarray, uvs: np.ndarray, texture_size: int, vertices: int) -> Mesh:
    """A mesh of `vertices` vertices whose colour is its texture's alone (ambient 1, no specular), textured black
    until Mesh.set_texture gives it a (texture_size, texture_size, 3) uint8 texture."""
    from stages.capture.render import Material

    return renderer.mesh(faces, uvs, np.zeros((texture_size, texture_size, 3), np.uint8), Material(ambient=1.0, specular=0.0),
                         vertices, anisotropy=4.0)
