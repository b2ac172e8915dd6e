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

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from calibration.camera import Camera
from calibration.poses import axis_angle_from_R
from stages.facemodel.posing import perturbed, posed_mesh

from .photometric import NeutralReference, PhotometricTerm, SummedTerms

if TYPE_CHECKING:
    from stages.facemodel.model import FaceModel

    from .artifact import TakeTrack
    from .params import TrackParams


@dataclass
class FrameFit:
    pose6: np.ndarray  # (6,) model to world
    b: np.ndarray  # (K,)
    rmse_px: float  # confidence-weighted landmark RMS
    residual_px: np.ndarray  # (C,) weighted RMS per camera (NaN where it has no weight)
    iterations: int
    converged: bool


def triangulated_landmarks(points3d: np.ndarray) -> int:
    """How many of a frame's landmarks (68, 3) the landmarks stage triangulated: with fewer than min_landmarks the
    frame is untracked (Tracker.track), and a neutral frame unusable."""
    return int(np.isfinite(points3d).all(axis=1).sum())


def rigid_start(model_points: np.ndarray, world_points: np.ndarray) -> np.ndarray:
    """pose6 of the rotation and translation taking model points onto world points (least squares, Umeyama)."""
    ok = np.isfinite(world_points).all(axis=1)
    a, w = model_points[ok], world_points[ok]
    ca, cw = a.mean(axis=0), w.mean(axis=0)
    U, _, Vt = np.linalg.svd((w - cw).T @ (a - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return np.concatenate([cw - R @ ca, axis_angle_from_R(R)])


def _landmark_block(cameras: list[Camera], x0, basis, landmarks, pose6, b, points, weights, jacobian: bool):
    """Pixel errors (C*68, 2), d(errors)/d(step) (C*68, 2, 6 + K) or None, and the weights (C*68,)."""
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
    n = len(cameras) * len(landmarks)
    return errors.reshape(n, 2), None if J is None else J.reshape(n, 2, -1), weights.ravel()


def _robust(r: np.ndarray, w: np.ndarray, huber: float) -> tuple[float, np.ndarray]:
    """Huber cost of weighted residual blocks r (M, d) and the IRLS weights (M,) of its Gauss-Newton step."""
    e2 = (r**2).sum(-1)
    rho = np.where(e2 <= huber**2, e2, 2 * huber * np.sqrt(e2) - huber**2)
    norm = np.sqrt(e2)
    return float((w * rho).sum()), w * np.where(norm <= huber, 1.0, huber / np.maximum(norm, 1e-12))


def _normal_equations(r: np.ndarray, J: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J^T W J and J^T W r of residual blocks r (M, d), J (M, d, D), weights (M,)."""
    used = w > 0
    Jf = J[used].reshape(-1, J.shape[-1])
    wf = np.repeat(w[used], J.shape[1])
    return (Jf * wf[:, None]).T @ Jf, Jf.T @ (wf * r[used].ravel())


def _sample_normal_equations(r: np.ndarray, G: np.ndarray, w: np.ndarray,
                             J_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J^T W J and J^T W r of scalar residuals r (R, P) on P points, weights w (R, P), whose Jacobians are the
    derivatives G (R, P, 3) with respect to their point times the point's J_world (P, 3, D): the R residuals of a
    point (one per camera and term) summed into its 3 x 3 block first, so that the D x D products are per point,
    not per residual."""
    used = w > 0  # False for NaN weights too (a residual NaN where a point did not project)
    w, r = np.where(used, w, 0.0), np.where(used, r, 0.0)
    G = np.where(used[..., None], G, 0.0)
    M = np.einsum("rpi,rpj->pij", w[..., None] * G, G)  # (P, 3, 3)
    v = np.einsum("rp,rpi->pi", w * r, G)  # (P, 3)
    J = J_world.reshape(-1, J_world.shape[-1])  # (P * 3, D)
    return J.T @ (M @ J_world).reshape(J.shape), J.T @ v.ravel()


def fit_frame(cameras: list[Camera], x0: np.ndarray, basis: np.ndarray, spread: np.ndarray, landmarks: np.ndarray,
              points: np.ndarray, confidence: np.ndarray, pose6: np.ndarray, b: np.ndarray, gamma: float = 1.0,
              huber_px: float = 3.0, iterations: int = 20, tolerance: float = 1e-7,
              rigid_only: bool = False, photometric: PhotometricTerm | SummedTerms | None = None,
              landmark_scale: float = 1.0, b_only: bool = False) -> FrameFit:
    """Fit one frame: points (C, 68, 2), confidence (C, 68); pose6, b the start; spread (K,) the
    components' standard deviations. rigid_only: the pose alone, b held (the initial registration); b_only: b
    alone, the pose held (refine_photometric's last solve).
    photometric: E_img with its references set (photometric.py), added to the landmark and prior terms.
    landmark_scale multiplies the landmark term (1 / the landmarks' noise variance, in refine_photometric).
    Converged: a step lowered the cost by at most `tolerance` of it, the model promised no more than that for the
    next step, or no step lowered it at any damping; otherwise the solve stopped at `iterations`."""
    if rigid_only and b_only:
        raise ValueError("fit_frame: rigid_only holds b and b_only holds the pose; ask for one of them")
    weights = landmark_scale * np.where(np.isfinite(points).all(axis=-1), confidence, 0.0)
    K = len(b)
    free = np.arange(6) if rigid_only else np.arange(6, 6 + K) if b_only else np.arange(6 + K)
    prior = np.zeros(6 + K)
    prior[6:] = gamma / spread**2

    def evaluate(pose6_: np.ndarray, b_: np.ndarray):
        """Cost, gradient and Gauss-Newton matrix at (pose6_, b_), and the landmark errors."""
        r, J, w = _landmark_block(cameras, x0, basis, landmarks, pose6_, b_, points, weights, True)
        cost, w_irls = _robust(r, w, huber_px)
        H, g = _normal_equations(r, J, w_irls)
        if photometric is not None:
            world, J_world = posed_mesh(x0, basis, pose6_, b_, photometric.samples, jacobian=True)
            r_img, G_img, w_img = photometric.residuals(world, True)
            cost_img, w_img = _robust(r_img.reshape(-1, 1), w_img.ravel(), photometric.huber)
            cost += cost_img
            H_img, g_img = _sample_normal_equations(r_img, G_img, w_img.reshape(r_img.shape), J_world)
            H, g = H + H_img, g + g_img
        cost += float((prior[6:] * b_**2).sum())
        H[np.diag_indices_from(H)] += prior
        g[6:] += prior[6:] * b_
        return cost, g, H, r

    current, g, H, errors = evaluate(pose6, b)
    damping = 1e-3
    converged = False
    it = 0
    while it < iterations:
        it += 1
        Hf, gf = H[np.ix_(free, free)], g[free]
        improved = False
        while damping < 1e8:
            step = np.zeros(6 + K)
            step[free] = np.linalg.solve(Hf + damping * np.diag(np.diag(Hf) + 1e-12), -gf)
            # the decrease the Gauss-Newton model promises for this step (g and H are half the cost's gradient and
            # Hessian); it falls as the damping grows, so below the tolerance no step of this model lowers the cost by
            # the tolerance and the solve ends without trying (a step that image noise or E_img's interpolated
            # gradient refuses would otherwise be retried at every damping up to the cap)
            if -(2 * gf @ step[free] + step[free] @ Hf @ step[free]) <= tolerance * max(current, 1e-12):
                converged = True
                break
            trial_pose, trial_b = (pose6 if b_only else perturbed(pose6, step)), b + step[6:]
            trial, trial_g, trial_H, trial_errors = evaluate(trial_pose, trial_b)
            if trial <= current:
                pose6, b, g, H, errors = trial_pose, trial_b, trial_g, trial_H, trial_errors
                improved = current - trial <= tolerance * max(current, 1e-12) or np.abs(step).max() < 1e-9
                current = trial
                damping = max(damping / 10, 1e-9)
                break
            damping *= 10
        else:
            converged = True  # no step lowers the cost: a minimum at this damping
            break
        if converged or improved:
            converged = True
            break
    e2 = ((errors**2).sum(-1)).reshape(weights.shape)
    total = weights.sum()
    per_camera = np.sqrt((weights * e2).sum(1) / np.where(weights.sum(1) > 0, weights.sum(1), np.nan))
    return FrameFit(pose6, b, float(np.sqrt((weights * e2).sum() / max(total, 1e-12))), per_camera, it, converged)


def refine_photometric(cameras: list[Camera], x0: np.ndarray, basis: np.ndarray, spread: np.ndarray, faces: np.ndarray,
                       landmarks: np.ndarray, points: np.ndarray, confidence: np.ndarray, fit: FrameFit,
                       term: PhotometricTerm | SummedTerms, gamma: float, huber_px: float, iterations: int,
                       image_tolerance: float, blurs_px: tuple[float, ...], rounds: int, min_noise_px: float,
                       b_refine_weight: float = 0.0, b_refine_huber: float | None = None,
                       hubers: tuple[float, ...] = ()) -> FrameFit:
    """The full objective from a landmark fit: visibility on its mesh, then per blur level (coarse to fine) and per
    Huber scale in `hubers` (wide to tight; none: the term's own) `rounds` alternations of the references (gains and
    appearances, or against a neutral frame gains and shading ratios) and a Levenberg-Marquardt solve, which
    stops at a relative decrease of image_tolerance (image noise makes the last digits meaningless). With
    b_refine_weight, a last solve of b alone, the pose held, with E_img at that weight (and at Huber scale
    b_refine_huber, where given): more of E_img pulls the pose off where it moves the weakly moved components closer
    (docs/stages/track.md, session 26), and the residuals that a tight Huber scale cuts in the pose's solve are those
    that carry these components (session 28)."""
    total_iterations = fit.iterations
    # the landmark term as a chi-square: divided by the landmarks' noise variance, estimated from the landmark
    # fit's residual (at least min_noise_px), so that E_img counts for more where the landmarks are poor
    scale = 1.0 / max(fit.rmse_px, min_noise_px) ** 2
    term.set_visibility(posed_mesh(x0, basis, fit.pose6, fit.b), faces)  # moves of a millimetre or two do not change it
    for blur in blurs_px:
        term.set_blur(blur)
        for huber in hubers or (term.huber,):
            term.set_huber(huber)
            for _ in range(rounds):
                term.set_reference(posed_mesh(x0, basis, fit.pose6, fit.b))
                fit = fit_frame(cameras, x0, basis, spread, landmarks, points, confidence, fit.pose6, fit.b,
                                gamma * scale, huber_px, iterations, image_tolerance, photometric=term,
                                landmark_scale=scale)
                total_iterations += fit.iterations
    if b_refine_weight > 0:
        term.set_weight(b_refine_weight)
        if b_refine_huber is not None:
            term.set_huber(b_refine_huber)
        term.set_reference(posed_mesh(x0, basis, fit.pose6, fit.b))
        fit = fit_frame(cameras, x0, basis, spread, landmarks, points, confidence, fit.pose6, fit.b, gamma * scale,
                        huber_px, iterations, image_tolerance, photometric=term, landmark_scale=scale, b_only=True)
        total_iterations += fit.iterations
    fit.iterations = total_iterations
    return fit


@dataclass
class ImageTerm:
    """E_img's configuration for a run of frames: the images, the mesh, the samples and the weights."""

    gray: list[list[np.ndarray | None]]  # per frame, per camera (H, W) uint8 (None: missing)
    faces: np.ndarray  # (F, 3) of the model, on its geometric vertices (FaceModel.welded_faces)
    samples: np.ndarray  # (P,) vertex ids (photometric.model_samples)
    weight: float
    sigma: float
    hubers: tuple[float, ...]  # TrackParams.image_huber: a solve at each scale, wide to tight
    blurs_px: tuple[float, ...]
    rounds: int
    tolerance: float
    min_noise_px: float  # TrackParams.landmark_noise_px
    b_refine_weight: float = 0.0  # TrackParams.b_refine_weight: E_img's weight in a last solve of b alone (0: none)
    b_refine_huber: float | None = None  # TrackParams.b_refine_huber: E_img's Huber scale there (None: the last)
    neutral: NeutralReference | None = None  # set: each camera against itself at the neutral frame
    with_views: bool = False  # with `neutral`: the cameras against each other as well (image_reference: both)

    @classmethod
    def from_params(cls, gray: list[list[np.ndarray | None]], faces: np.ndarray, samples: np.ndarray,
                    p: TrackParams) -> ImageTerm:
        """E_img as the stage's params set it (the reference against the neutral frame is registered apart)."""
        return cls(gray, faces, samples, p.image_weight, p.image_sigma, tuple(p.image_huber), tuple(p.image_blur_px),
                   p.image_rounds, p.image_tolerance, p.landmark_noise_px, p.b_refine_weight, p.b_refine_huber,
                   with_views=p.image_reference == "both")

    def frame(self, cameras: list[Camera], t: int) -> PhotometricTerm | SummedTerms:
        term = PhotometricTerm(cameras, self.gray[t], self.samples, self.weight, self.sigma, self.hubers[0],
                               neutral=self.neutral)
        if self.neutral is None or not self.with_views:
            return term
        return SummedTerms([PhotometricTerm(cameras, self.gray[t], self.samples, self.weight, self.sigma, self.hubers[0]),
                            term])


@dataclass(frozen=True, eq=False)  # eq: arrays have no truth value
class Tracker:
    """A recording's tracking problem: its calibrated cameras, the face model's arrays the fit reads, and the
    solver's settings (TrackParams), so that a run of frames and a neutral registration take their data alone."""

    cameras: list[Camera]
    x0: np.ndarray  # (N, 3) the model's mean shape
    basis: np.ndarray  # (K, N, 3)
    spread: np.ndarray  # (K,) each component's standard deviation over the face rig's targets (the prior's scale)
    landmarks: np.ndarray  # (68,) vertex ids
    gamma: float
    huber_px: float
    iterations: int
    tolerance: float
    min_landmarks: int
    max_gap: int

    @classmethod
    def from_params(cls, cameras: list[Camera], model: FaceModel, p: TrackParams) -> Tracker:
        """The problem of these cameras with the model's arrays and the stage's solver settings."""
        return cls(cameras, model.x0, model.basis, model.spread, model.landmarks, p.gamma, p.huber_px, p.iterations,
                   p.tolerance, p.min_landmarks, p.max_gap)

    def track(self, points: np.ndarray, confidence: np.ndarray, points3d: np.ndarray,
              image: ImageTerm | None = None) -> TakeTrack:
        """A run of frames: points (T, C, 68, 2), confidence (T, C, 68), points3d (T, 68, 3) from the landmarks
        stage; with `image`, each frame's landmark fit is refined with E_img. Frames with fewer than
        min_landmarks triangulated points are untracked; gaps of at most max_gap such frames between tracked
        ones are interpolated (and flagged)."""
        from .artifact import TakeTrack

        T, C, K = len(points), len(self.cameras), len(self.spread)
        out = TakeTrack(np.full((T, 6), np.nan), np.full((T, K), np.nan), np.full(T, np.nan), np.full((T, C), np.nan),
                        np.zeros(T, np.int16), np.zeros(T, bool), np.zeros(T, bool), np.zeros(T, bool),
                        np.full((T, 6), np.nan), np.full((T, K), np.nan))
        cameras, x0, basis, spread, landmarks = self.cameras, self.x0, self.basis, self.spread, self.landmarks
        gamma, huber_px, iterations = self.gamma, self.huber_px, self.iterations
        pose, b = None, np.zeros(K)
        for t in range(T):
            if triangulated_landmarks(points3d[t]) < self.min_landmarks:
                pose = None  # lost: the next tracked frame registers afresh
                continue
            if pose is None:
                pose = rigid_start(x0[landmarks], points3d[t])
                pose = fit_frame(cameras, x0, basis, spread, landmarks, points[t], confidence[t], pose, b, gamma,
                                 huber_px, iterations, self.tolerance, rigid_only=True).pose6
            fit = fit_frame(cameras, x0, basis, spread, landmarks, points[t], confidence[t], pose, b, gamma, huber_px,
                            iterations, self.tolerance)
            out.pose_landmarks[t], out.b_landmarks[t] = fit.pose6, fit.b
            if image is not None:
                fit = refine_photometric(cameras, x0, basis, spread, image.faces, landmarks, points[t], confidence[t],
                                         fit, image.frame(cameras, t), gamma, huber_px, iterations, image.tolerance,
                                         image.blurs_px, image.rounds, image.min_noise_px, image.b_refine_weight,
                                         image.b_refine_huber, image.hubers)
            pose, b = fit.pose6, fit.b
            out.pose[t], out.b[t], out.rmse_px[t], out.residual_px[t] = fit.pose6, fit.b, fit.rmse_px, fit.residual_px
            out.iterations[t], out.converged[t], out.tracked[t] = fit.iterations, fit.converged, True
        _bridge(out, self.max_gap)
        return out

    def register_neutral(self, points: np.ndarray, confidence: np.ndarray, points3d: np.ndarray,
                         gray: list[np.ndarray | None], image: ImageTerm) -> tuple[TakeTrack, NeutralReference]:
        """The neutral frame's registration (points (C, 68, 2), confidence (C, 68), points3d (68, 3), its grey
        images): a one-frame run with multi-view consistency, and its grey levels of the samples per camera."""
        views = replace(image, gray=[gray], neutral=None)
        track = replace(self, min_landmarks=1, max_gap=0).track(points[None], confidence[None], points3d[None], views)
        world = posed_mesh(self.x0, self.basis, track.pose[0], track.b[0])
        term = views.frame(self.cameras, 0)
        term.set_visibility(world, image.faces)
        return track, term.neutral_reference(world, image.blurs_px)


def _bridge(track, max_gap: int) -> None:
    """Interpolate pose and b linearly across runs of at most max_gap untracked frames between tracked ones."""
    tracked = np.flatnonzero(track.tracked)
    for a, z in zip(tracked[:-1], tracked[1:]):
        if 1 < z - a <= max_gap + 1:
            s = (np.arange(a + 1, z) - a)[:, None] / (z - a)
            track.pose[a + 1:z] = (1 - s) * track.pose[a] + s * track.pose[z]  # small motions between frames
            track.b[a + 1:z] = (1 - s) * track.b[a] + s * track.b[z]
            track.interpolated[a + 1:z] = True
