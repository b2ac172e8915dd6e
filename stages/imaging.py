"""Image measurements shared by track (E_img) and texture: bilinear sampling, and per-camera gains.

`sample_bilinear` weighs in float64 and interpolates in the image's own float type or in the one asked for (numpy,
not cv2.remap, whose fixed-point weights move in steps of 1/32 px: the tracker needs a continuous cost, texture
exact colours).
`fit_gains` explains each camera's samples as its gain times a common appearance per point, by alternating
the two closed forms.
"""

from __future__ import annotations

import numpy as np


def sample_bilinear(image: np.ndarray, px: np.ndarray, dtype: type | None = None) -> np.ndarray:
    """Bilinear samples (M, K) of image (H, W, K) at pixels px (M, 2) (x, y; pixel centres at integers),
    clamped at the border; NaN where px is not finite. The samples and their arithmetic are in `dtype`; by default
    float64 images give float64, others float32. A float32 image sampled in float64 gives exactly what its float64
    copy would, without the copy: only the four corners of each sample are converted."""
    if dtype is None:
        dtype = np.float64 if image.dtype == np.float64 else np.float32
    if image.dtype not in (np.float32, np.float64):
        image = np.asarray(image, dtype=dtype)
    h, w = image.shape[:2]
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    ok = np.isfinite(px[:, 0]) & np.isfinite(px[:, 1])
    x = np.clip(np.where(ok, px[:, 0], 0.0), 0, w - 1)
    y = np.clip(np.where(ok, px[:, 1], 0.0), 0, h - 1)
    x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0).astype(dtype)[:, None], (y - y0).astype(dtype)[:, None]
    pixels = image.reshape(h * w, -1)

    def corner(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:  # np.take of flat rows: cheaper than image[yy, xx]
        return np.take(pixels, yy * w + xx, axis=0).astype(dtype, copy=False)

    top = corner(y0, x0) * (1 - fx) + corner(y0, x1) * fx
    bottom = corner(y1, x0) * (1 - fx) + corner(y1, x1) * fx
    out = top * (1 - fy) + bottom * fy
    out[~ok] = np.nan
    return out


def fit_gains(values: np.ndarray, weights: np.ndarray, rounds: int, gain: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per camera and channel gains (C, K) and per point appearances (N, K) with values (C, N, K) ~ gain x
    appearance, each sample weighted by weights (C, N) (0: not seen). Gains start from `gain` (or 1), a camera
    with no weight keeps 1, and they are normalised to a geometric mean of 1 over the cameras that are used."""
    w = weights[..., None]
    x = np.where(w > 0, values, 0.0)
    gain = np.ones(values.shape[::2]) if gain is None else np.array(gain, dtype=float).reshape(values.shape[0], -1)
    used = weights.sum(axis=1) > 0

    def appearance_of(g: np.ndarray) -> np.ndarray:
        return (w * x / g[:, None]).sum(0) / np.maximum(w.sum(0), 1e-12)

    for _ in range(rounds):
        appearance = appearance_of(gain)
        gain = (w * x * appearance).sum(1) / np.maximum((w * appearance**2).sum(1), 1e-12)
        gain[~used] = 1.0
        if used.any():
            gain /= np.exp(np.log(gain[used]).mean(axis=0))
    return gain, appearance_of(gain)
