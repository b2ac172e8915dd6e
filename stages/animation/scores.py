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


def independent_floor(z: np.ndarray, state: np.ndarray, independent: np.ndarray, folds: np.ndarray,
                      scored: np.ndarray | None = None, draws: int = 20, seed: int = 0) -> dict[str, float]:
    """An estimate of what no predictor from the labels can explain of the latents z (N, L), when some of the face's
    state (N, S) varies independently of them (independent: (S,) bool; in the synthetic studio the head's pose and
    the eyes).

    A kernel ridge regression z ~ g(state) (RBF; lengthscale and ridge chosen by cross-validation over `folds`, (N,)
    fold ids, e.g. blocks of frames) models the latents. Cross-fitted: for each fold, g fitted on the others is
    evaluated at the fold's rows with their independent columns drawn at random from all rows. The variance over the
    draws, averaged over the `scored` rows (default all), estimates E_rest Var_indep g: a predictor that knows only
    what the labels drive keeps at least this mean square error in expectation, since for each value of the rest
    the best it can do is g's mean over the independent state. A fit also follows its data's noise, some of it
    along the independent columns: the same procedure with those columns shuffled first (so that they explain
    nothing) measures that part, `null_rmse`, and `floor_rmse` is the root of the difference of the squares.
    Also returns `state_rmse_cv` (g's cross-validated error over the scored rows: what the state explains; the rest
    is noise or what g misses) and `state_explained` (1 - that error's square / z's variance there). NaN with
    fewer than two folds."""
    nan = {"floor_rmse": float("nan"), "null_rmse": float("nan"), "state_rmse_cv": float("nan"),
           "state_explained": float("nan")}
    if len(np.unique(folds)) < 2:
        return nan
    scored = np.ones(len(z), bool) if scored is None else scored
    centred = np.asarray(z, np.float64) - np.asarray(z, np.float64).mean(axis=0)
    spread = state.std(axis=0)
    x = (state - state.mean(axis=0)) / np.where(spread > 0, spread, 1.0)
    rng = np.random.default_rng(seed)
    variance, mse_cv = _cross_fitted_variance(centred, x, independent, folds, scored, draws, rng)
    shuffled = x.copy()
    shuffled[:, independent] = x[np.ix_(rng.permutation(len(x)), independent)]
    null, _ = _cross_fitted_variance(centred, shuffled, independent, folds, scored, draws, rng)
    return {"floor_rmse": float(np.sqrt(max(variance - null, 0.0))), "null_rmse": float(np.sqrt(null)),
            "state_rmse_cv": float(np.sqrt(mse_cv)), "state_explained": float(1 - mse_cv / (centred[scored] ** 2).mean())}


def _cross_fitted_variance(centred: np.ndarray, x: np.ndarray, independent: np.ndarray, folds: np.ndarray,
                           scored: np.ndarray, draws: int, rng: np.random.Generator) -> tuple[float, float]:
    """independent_floor's two figures for standardised features x: the mean over the scored rows of the cross-fitted
    g's variance over draws of the independent columns, and g's cross-validated mean square error there."""
    groups = np.unique(folds)
    ridges = (0.01, 0.1, 1.0)
    errors = {}
    for lengthscale in (0.5, 1.0, 2.0, 4.0):
        err = np.zeros(len(ridges))
        for g in groups:
            test, train = folds == g, folds != g
            # one eigendecomposition of the kernel serves every ridge
            values, vectors = np.linalg.eigh(_rbf(x[train], x[train], lengthscale))
            mean = centred[train].mean(axis=0)
            projected = vectors.T @ (centred[train] - mean)
            cross = _rbf(x[test], x[train], lengthscale) @ vectors
            rows = scored[test]
            for k, ridge in enumerate(ridges):
                predicted = cross @ (projected / (values + ridge)[:, None]) + mean
                err[k] += float(((predicted - centred[test])[rows] ** 2).sum())
        for k, ridge in enumerate(ridges):
            errors[lengthscale, ridge] = err[k]
    lengthscale, ridge = min(errors, key=errors.get)
    variance = np.zeros(len(x))
    for g in groups:
        test, train = folds == g, folds != g
        # decomposed again rather than kept from the search: (fold, lengthscale) pairs of N^2 each would be held
        values, vectors = np.linalg.eigh(_rbf(x[train], x[train], lengthscale))
        mean = centred[train].mean(axis=0)
        alpha = vectors @ ((vectors.T @ (centred[train] - mean)) / (values + ridge)[:, None])
        rows = np.flatnonzero(test)
        samples = []
        for _ in range(draws):
            drawn = x[rows].copy()
            drawn[:, independent] = x[np.ix_(rng.integers(0, len(x), len(rows)), independent)]
            samples.append(_rbf(drawn, x[train], lengthscale) @ alpha)
        variance[rows] = np.stack(samples).var(axis=0, ddof=1).mean(axis=1)
    return float(variance[scored].mean()), errors[lengthscale, ridge] / (scored.sum() * centred.shape[1])
