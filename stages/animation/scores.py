"""The animation's figures: latent RMSE, the mouth's 3-D error in millimetres (what a person would judge), and how much
of the latents is frame-to-frame noise that no predictor of the next frame can follow."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from stages.facemodel.posing import deformed

MOUTH_LANDMARKS = np.arange(48, 68)  # of the 68-point scheme: the outer and inner lip contours


def rmse(predicted: list[np.ndarray], truth: list[np.ndarray]) -> float:
    """RMSE over every element of every sequence (frame 0 of each, the decoder's given start, left out)."""
    err = np.concatenate([(p[1:] - t[1:]).ravel() for p, t in zip(predicted, truth)])
    return float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")


def mouth_points(x0: np.ndarray, basis: np.ndarray, landmarks: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, 20, 3) metres in the model frame: the mouth landmarks of the face with PCA weights b (T, K)."""
    return deformed(x0, basis, np.asarray(b, np.float64), landmarks[MOUTH_LANDMARKS])


def mouth_error_mm(x0: np.ndarray, basis: np.ndarray, landmarks: np.ndarray, b: list[np.ndarray],
                   b_true: list[np.ndarray]) -> float:
    """Mean distance (mm) of the mouth landmarks between weights b and b_true, over frames 1.. of each sequence."""
    pred = mouth_points(x0, basis, landmarks, np.concatenate([q[1:] for q in b]))
    true = mouth_points(x0, basis, landmarks, np.concatenate([q[1:] for q in b_true]))
    return float(1000 * np.linalg.norm(pred - true, axis=2).mean())


def noise_floor(zn: list[np.ndarray]) -> float:
    """The RMS per element of white noise that alone would give the normalised latents' second differences within
    each sequence: sqrt(mean |z[t+1] - 2 z[t] + z[t-1]|^2 / 6). An upper bound of the noise (smooth motion adds its
    curvature), and so roughly the error that even a perfect model of the face's motion would keep."""
    d2 = [(q[2:] - 2 * q[1:-1] + q[:-2]).ravel() for q in zn if len(q) >= 3]
    return float(np.sqrt(np.mean(np.concatenate(d2) ** 2) / 6)) if d2 else float("nan")


def latent_spectrum(zn: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The principal components of the normalised latents of every sequence, by decreasing variance: each one's share
    of the variance and its lag-1 autocorrelation within the sequences, (L,) each. A component that carries variance
    but little autocorrelation is frame-to-frame noise."""
    frames = np.concatenate(zn).astype(np.float64)
    mean = frames.mean(axis=0)
    _, singular, vt = np.linalg.svd(frames - mean, full_matrices=False)
    pcs = [(q - mean) @ vt.T for q in zn if len(q) >= 2]
    now, after = np.concatenate([q[:-1] for q in pcs]), np.concatenate([q[1:] for q in pcs])
    lag1 = (now * after).sum(axis=0) / np.sqrt((now**2).sum(axis=0) * (after**2).sum(axis=0))
    return singular**2 / (singular**2).sum(), lag1


CONTEXT_SUFFIX = {"next": "", "current": "_current_only"}  # the network, the current-label-only ablation


def test_figures(predicted: dict[str, list[np.ndarray]], truth: list[np.ndarray], to_weights: Callable[[np.ndarray], np.ndarray],
                 tracked: list[np.ndarray], x0: np.ndarray, basis: np.ndarray, landmarks: np.ndarray) -> dict[str, float]:
    """`rmse_test` and `mouth_err_mm_test` (with `_current_only` for the ablation) of the held-out sequences decoded
    per network (predicted: "next" / "current" -> normalised latents), against their latents (truth) and at the mouth
    against the tracked weights; to_weights turns one sequence's normalised latents into PCA weights."""
    out = {}
    for context, z in predicted.items():
        suffix = CONTEXT_SUFFIX[context]
        out["rmse_test" + suffix] = rmse(z, truth)
        out["mouth_err_mm_test" + suffix] = mouth_error_mm(x0, basis, landmarks, [to_weights(q) for q in z], tracked)
    return out
