"""Per-frame tracking of head pose and PCA weights (paper Eq. 4, its landmark and prior terms).

E(T, b) = sum_c,k w_ck rho(|pi_c(T(x0 + B b)_k) - p_ck|^2) + gamma * sum_j (b_j / s_j)^2

with p_ck the landmarks stage's points, w_ck their confidences, rho Huber's loss on the pixel error
(scale `huber_px`), s_j each component's standard deviation over the face rig's targets (so gamma is
unitless: a weight of one standard deviation costs gamma px^2). Levenberg-Marquardt on the normal
equations with the analytic Jacobian of stages/facemodel/posing.py, warm-started from the frame before;
the first frame of a run starts from the closed-form rigid fit of the model's landmarks to the
triangulated ones (Umeyama, no scale), so every chunk of frames stands alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.camera import Camera
from calibration.poses import axis_angle_from_R
from stages.facemodel.posing import perturbed, posed_mesh


@dataclass
class FrameFit:
    pose6: np.ndarray  # (6,) model to world
    b: np.ndarray  # (K,)
    rmse_px: float  # confidence-weighted landmark RMS
    residual_px: np.ndarray  # (C,) weighted RMS per camera (NaN where it has no weight)
    iterations: int
    converged: bool


def rigid_start(model_points: np.ndarray, world_points: np.ndarray) -> np.ndarray:
    """pose6 of the rotation and translation taking model points onto world points (least squares, Umeyama)."""
    ok = np.isfinite(world_points).all(axis=1)
    a, w = model_points[ok], world_points[ok]
    ca, cw = a.mean(axis=0), w.mean(axis=0)
    U, _, Vt = np.linalg.svd((w - cw).T @ (a - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return np.concatenate([cw - R @ ca, axis_angle_from_R(R)])


def _residuals(cameras: list[Camera], x0, basis, landmarks, pose6, b, points, weights, jacobian: bool):
    """Pixel errors (C, 68, 2) and, with jacobian, d(errors)/d(step) (C, 68, 2, 6 + K)."""
    out = posed_mesh(x0, basis, pose6, b, landmarks, jacobian=jacobian)
    world, J_world = out if jacobian else (out, None)
    errors = np.zeros((len(cameras), len(landmarks), 2))
    J = np.zeros((len(cameras), len(landmarks), 2, J_world.shape[-1])) if jacobian else None
    for c, cam in enumerate(cameras):
        if not (weights[c] > 0).any():
            continue
        if jacobian:
            px, J_px = cam.project(world, jacobian=True)
            J[c] = np.einsum("nij,njk->nik", J_px, J_world)
        else:
            px = cam.project(world)
        errors[c] = px - np.nan_to_num(points[c])
    return errors, J


def fit_frame(cameras: list[Camera], x0: np.ndarray, basis: np.ndarray, spread: np.ndarray, landmarks: np.ndarray,
              points: np.ndarray, confidence: np.ndarray, pose6: np.ndarray, b: np.ndarray, gamma: float = 1.0,
              huber_px: float = 3.0, iterations: int = 20, tolerance: float = 1e-7,
              rigid_only: bool = False) -> FrameFit:
    """Fit one frame: points (C, 68, 2), confidence (C, 68); pose6, b the start; spread (K,) the
    components' standard deviations. rigid_only: the pose alone, b held (the initial registration)."""
    weights = np.where(np.isfinite(points).all(axis=-1), confidence, 0.0)
    K = len(b)
    free = np.arange(6) if rigid_only else np.arange(6 + K)
    prior = np.zeros(6 + K)
    prior[6:] = gamma / spread**2

    def cost(errors: np.ndarray, b_: np.ndarray) -> float:
        e2 = (errors**2).sum(-1)
        rho = np.where(e2 <= huber_px**2, e2, 2 * huber_px * np.sqrt(e2) - huber_px**2)
        return float((weights * rho).sum() + (prior[6:] * b_**2).sum())

    errors, J = _residuals(cameras, x0, basis, landmarks, pose6, b, points, weights, True)
    current = cost(errors, b)
    damping = 1e-3
    converged = False
    it = 0
    while it < iterations:
        it += 1
        norm = np.linalg.norm(errors, axis=-1)
        w = weights * np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12))  # IRLS weights of Huber
        H = np.einsum("ck,ckip,ckiq->pq", w, J, J)
        g = np.einsum("ck,ckip,cki->p", w, J, errors)
        H[np.diag_indices_from(H)] += prior
        g[6:] += prior[6:] * b
        Hf, gf = H[np.ix_(free, free)], g[free]
        improved = False
        while damping < 1e8:
            step = np.zeros(6 + K)
            step[free] = np.linalg.solve(Hf + damping * np.diag(np.diag(Hf) + 1e-12), -gf)
            trial_pose, trial_b = perturbed(pose6, step), b + step[6:]
            trial_errors, trial_J = _residuals(cameras, x0, basis, landmarks, trial_pose, trial_b, points, weights, True)
            trial = cost(trial_errors, trial_b)
            if trial <= current:
                pose6, b, errors, J = trial_pose, trial_b, trial_errors, trial_J
                improved = current - trial <= tolerance * max(current, 1e-12) or np.abs(step).max() < 1e-9
                current = trial
                damping = max(damping / 10, 1e-9)
                break
            damping *= 10
        else:
            converged = True  # no step lowers the cost: a minimum at this damping
            break
        if improved:
            converged = True
            break
    total = weights.sum()
    e2 = (errors**2).sum(-1)
    per_camera = np.sqrt((weights * e2).sum(1) / np.where(weights.sum(1) > 0, weights.sum(1), np.nan))
    return FrameFit(pose6, b, float(np.sqrt((weights * e2).sum() / max(total, 1e-12))), per_camera, it, converged)


def track_frames(cameras: list[Camera], x0: np.ndarray, basis: np.ndarray, spread: np.ndarray, landmarks: np.ndarray,
                 points: np.ndarray, confidence: np.ndarray, points3d: np.ndarray, gamma: float, huber_px: float,
                 iterations: int, tolerance: float, min_landmarks: int, max_gap: int):
    """A run of frames: points (T, C, 68, 2), confidence (T, C, 68), points3d (T, 68, 3) from the landmarks
    stage. Frames with fewer than min_landmarks triangulated points are untracked; gaps of at most max_gap
    such frames between tracked ones are interpolated (and flagged). Returns a TakeTrack."""
    from .artifact import TakeTrack

    T, C, K = len(points), len(cameras), len(spread)
    out = TakeTrack(np.full((T, 6), np.nan), np.full((T, K), np.nan), np.full(T, np.nan), np.full((T, C), np.nan),
                    np.zeros(T, np.int16), np.zeros(T, bool), np.zeros(T, bool), np.zeros(T, bool))
    pose, b = None, np.zeros(K)
    for t in range(T):
        if np.isfinite(points3d[t]).all(axis=1).sum() < min_landmarks:
            pose = None  # lost: the next tracked frame registers afresh
            continue
        if pose is None:
            pose = rigid_start(x0[landmarks], points3d[t])
            pose = fit_frame(cameras, x0, basis, spread, landmarks, points[t], confidence[t], pose, b, gamma, huber_px,
                             iterations, tolerance, rigid_only=True).pose6
        fit = fit_frame(cameras, x0, basis, spread, landmarks, points[t], confidence[t], pose, b, gamma, huber_px,
                        iterations, tolerance)
        pose, b = fit.pose6, fit.b
        out.pose[t], out.b[t], out.rmse_px[t], out.residual_px[t] = fit.pose6, fit.b, fit.rmse_px, fit.residual_px
        out.iterations[t], out.converged[t], out.tracked[t] = fit.iterations, fit.converged, True
    _bridge(out, max_gap)
    return out


def _bridge(track, max_gap: int) -> None:
    """Interpolate pose and b linearly across runs of at most max_gap untracked frames between tracked ones."""
    tracked = np.flatnonzero(track.tracked)
    for a, z in zip(tracked[:-1], tracked[1:]):
        if 1 < z - a <= max_gap + 1:
            s = (np.arange(a + 1, z) - a)[:, None] / (z - a)
            track.pose[a + 1:z] = (1 - s) * track.pose[a] + s * track.pose[z]  # small motions between frames
            track.b[a + 1:z] = (1 - s) * track.b[a] + s * track.b[z]
            track.interpolated[a + 1:z] = True
