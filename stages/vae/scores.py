"""The vae's figures on held-out frames: PSNR (of whole images, or over a mask), SSIM, sharpness."""

from __future__ import annotations

import numpy as np


def psnr_db(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per image (N,) PSNR in dB (peak 1) of (N, S, S, 3) images in [0, 1]."""
    mse = ((a - b) ** 2).reshape(len(a), -1).mean(axis=1)
    return 10 * np.log10(1.0 / np.maximum(mse, 1e-12))


def ssim(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per image (N,) SSIM (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03, peak 1), mean over channels."""
    import cv2

    c1, c2 = 0.01**2, 0.03**2

    def blur(m: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(m, (0, 0), 1.5, borderType=cv2.BORDER_REFLECT)

    out = []
    for x, y in zip(a.astype(np.float64), b.astype(np.float64)):
        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
        out.append(float((((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))).mean()))
    return np.array(out)


def gradient_energy(images: np.ndarray) -> float:
    """Mean squared finite-difference gradient of (N, S, S, 3) images: how much fine detail they hold."""
    dx = np.diff(images, axis=2)
    dy = np.diff(images, axis=1)
    return float((dx**2).mean() + (dy**2).mean())


def sharpness_ratio(reconstructions: np.ndarray, targets: np.ndarray) -> float:
    """Gradient energy of reconstructions over that of their targets: 1 as sharp, below 1 blurred."""
    return gradient_energy(reconstructions) / max(gradient_energy(targets), 1e-20)


def masked_psnr_db(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR in dB (peak 1) of two (H, W, 3) images in [0, 1] over the pixels where mask (H, W) is True; NaN for an
    empty mask."""
    if not mask.any():
        return float("nan")
    mse = float(((a[mask] - b[mask]) ** 2).mean())
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))
