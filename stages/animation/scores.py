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


def _rbf(a: np.ndarray, b: np.ndarray, lengthscale: float) -> np.ndarray:
    """exp(-|a - b|^2 / (2 l^2 d)) between the rows of two standardised feature matrices (d features)."""
    sq = (a**2).sum(axis=1)[:, None] + (b**2).sum(axis=1)[None, :] - 2 * a @ b.T
    return np.exp(-np.maximum(sq, 0) / (2 * lengthscale**2 * a.shape[1]))


def independent_floor(z: np.ndarray, state: np.ndarray, independent: np.ndarray, groups: np.ndarray,
                      draws: int = 20, seed: int = 0) -> dict[str, float]:
    """What no predictor from the labels can explain of the latents z (N, L), when some of the face's state (N, S)
    varies independently of them (independent: (S,) bool; in the synthetic studio the head's pose and the eyes).

    A kernel ridge regression z ~ g(state) (RBF, its lengthscale and ridge chosen by leave-one-group-out, groups
    (N,) e.g. the takes) models the latents; the variance of g over the independent columns, drawn from their own
    marginal while the rest stays (the rows' independent columns permuted), is E_rest Var_indep g: a predictor
    that knows only what the labels drive keeps at least this mean square error, since for each value of the rest
    the best it can do is g's mean over the independent state. Returns `floor_rmse` (its root), `state_rmse_cv`
    (g's cross-validated error: what the state explains, the rest is noise or what g misses) and `state_explained`
    (1 - that error's square / z's variance)."""
    z = np.asarray(z, np.float64)
    centred = z - z.mean(axis=0)
    spread = state.std(axis=0)
    x = (state - state.mean(axis=0)) / np.where(spread > 0, spread, 1.0)
    best = (np.inf, 1.0, 1.0)
    for lengthscale in (0.5, 1.0, 2.0, 4.0):
        for ridge in (0.01, 0.1, 1.0):
            err = 0.0
            for g in np.unique(groups):
                test = groups == g
                k = _rbf(x[~test], x[~test], lengthscale)
                mean = centred[~test].mean(axis=0)
                alpha = np.linalg.solve(k + ridge * np.eye(len(k)), centred[~test] - mean)
                err += float(((_rbf(x[test], x[~test], lengthscale) @ alpha + mean - centred[test]) ** 2).sum())
            if err < best[0]:
                best = (err, lengthscale, ridge)
    err, lengthscale, ridge = best
    alpha = np.linalg.solve(_rbf(x, x, lengthscale) + ridge * np.eye(len(x)), centred)
    rng = np.random.default_rng(seed)
    samples = []
    for _ in range(draws):
        drawn = x.copy()
        drawn[:, independent] = x[rng.permutation(len(x))][:, independent]
        samples.append(_rbf(drawn, x, lengthscale) @ alpha)
    floor = float(np.stack(samples).var(axis=0).mean())
    mse_cv = err / centred.size
    return {"floor_rmse": float(np.sqrt(floor)), "state_rmse_cv": float(np.sqrt(mse_cv)),
            "state_explained": float(1 - mse_cv / (centred**2).mean())}
