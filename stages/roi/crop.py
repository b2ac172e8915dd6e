"""The texture-space crop of the paper's Fig. 2: facemodel's ROI rectangle (u0, v0, u1, v1, UV with v up) cut
out of a full texture (row 0 = v 1) and resized to a square of `size` texels by area averaging."""

from __future__ import annotations

import numpy as np


def roi_pixels(roi: tuple[float, float, float, float], texture_size: int) -> tuple[int, int, int, int]:
    """The ROI as texel rows and columns (row0, row1, col0, col1), half-open, of a texture_size texture."""
    u0, v0, u1, v1 = roi
    if not (0 <= u0 < u1 <= 1 and 0 <= v0 < v1 <= 1):
        raise ValueError(f"the ROI {list(roi)} is not inside the texture (0 <= u0 < u1 <= 1, 0 <= v0 < v1 <= 1)")
    row0, row1 = int(np.floor((1 - v1) * texture_size)), int(np.ceil((1 - v0) * texture_size))
    col0, col1 = int(np.floor(u0 * texture_size)), int(np.ceil(u1 * texture_size))
    if row1 - row0 < 2 or col1 - col0 < 2:
        raise ValueError(f"the ROI {list(roi)} covers fewer than 2x2 texels of a {texture_size}-texel texture")
    return row0, row1, col0, col1


def crop(texture: np.ndarray, roi: tuple[float, float, float, float], size: int) -> np.ndarray:
    """(size, size, 3) float32: the ROI of a (S, S, 3) texture, resized (area averaging when shrinking)."""
    import cv2

    if texture.ndim != 3 or texture.shape[0] != texture.shape[1] or texture.shape[2] != 3:
        raise ValueError(f"a texture must be square RGB, not of shape {texture.shape}")
    if not np.isfinite(texture).all():
        raise ValueError("the texture holds NaN or infinite values")
    row0, row1, col0, col1 = roi_pixels(roi, texture.shape[0])
    part = np.ascontiguousarray(texture[row0:row1, col0:col1], dtype=np.float32)
    shrink = size < min(part.shape[:2])
    return cv2.resize(part, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
