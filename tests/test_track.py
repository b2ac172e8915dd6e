"""The tracker: posed_mesh and its Jacobian, the per-frame solve on exact and corrupted data, the tiny preset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.camera import Camera
from calibration.poses import T_from_pose6
from stages.facemodel.posing import perturbed, posed_mesh
from stages.track.solve import fit_frame, rigid_start


@pytest.fixture
def model():
    rng = np.random.default_rng(3)
    x0 = rng.normal(scale=0.05, size=(200, 3))
    basis = np.linalg.qr(rng.normal(size=(600, 15)))[0].T.reshape(15, 200, 3)  # orthonormal, as PCA gives
    landmarks = rng.choice(200, size=68, replace=False)
    spread = np.linspace(0.02, 0.002, 15)
    return x0, basis, landmarks, spread


def _cameras(n: int = 6) -> list[Camera]:
    from stages.capture.studio import look_at

    cams = []
    for i, az in enumerate(np.linspace(-0.8, 0.8, n)):
        R, t = look_at(np.array([np.sin(az), 0.1 * (i % 2), np.cos(az)]), np.zeros(3))
        K = np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]])
        cams.append(Camera(f"c{i}", 640, 480, K, np.array([-0.1, 0.05, 0.0, 0.0]), R, t))
    return cams


def test_posed_mesh_jacobian_matches_finite_differences(model):
    x0, basis, landmarks, _ = model
    pose = np.array([0.01, -0.02, 0.03, 0.3, -0.5, 0.2])
    b = np.linspace(-0.01, 0.01, 15)
    world, J = posed_mesh(x0, basis, pose, b, landmarks, jacobian=True)
    np.testing.assert_allclose(world, (T_from_pose6(pose)[:3, :3] @ (x0[landmarks] + np.tensordot(b, basis[:, landmarks], 1)).T).T
                               + pose[:3], atol=1e-12)
    eps = 1e-6
    for k in range(21):
        step = np.zeros(21)
        step[k] = eps
        hi = posed_mesh(x0, basis, perturbed(pose, step), b + step[6:], landmarks)
        lo = posed_mesh(x0, basis, perturbed(pose, -step), b - step[6:], landmarks)
        np.testing.assert_allclose(J[:, :, k], (hi - lo) / (2 * eps), atol=1e-7)


def test_a_frame_is_recovered_from_exact_landmarks(model):
    x0, basis, landmarks, spread = model
    cams = _cameras()
    truth_pose = np.array([0.005, -0.01, 0.02, 0.1, -0.2, 0.05])
    truth_b = spread * np.linspace(-1.5, 1.5, 15)
    world = posed_mesh(x0, basis, truth_pose, truth_b, landmarks)
    points = np.stack([c.project(world) for c in cams])
    start = rigid_start(x0[landmarks], world + np.random.default_rng(0).normal(scale=0.002, size=world.shape))
    fit = fit_frame(cams, x0, basis, spread, landmarks, points, np.ones((6, 68)), start, np.zeros(15), gamma=0.0,
                    iterations=50, tolerance=1e-14)
    assert fit.converged and fit.rmse_px < 1e-6
    np.testing.assert_allclose(fit.pose6, truth_pose, atol=1e-7)
    np.testing.assert_allclose(fit.b, truth_b, atol=1e-7)
    # b alone (refine_photometric's last solve with b_refine_weight): the pose stays where it is given, to the bit,
    # and b, started at the truth, takes up what it can of the pose's error
    held = truth_pose + np.array([0.0002, 0.0, 0.0, 0.0, 0.0, 0.0])  # 0.2 mm off in x
    moved = np.stack([c.project(posed_mesh(x0, basis, held, truth_b, landmarks)) for c in cams])
    start_px = float(np.sqrt(((moved - points) ** 2).sum(-1).mean()))
    b_only = fit_frame(cams, x0, basis, spread, landmarks, points, np.ones((6, 68)), held, truth_b, gamma=0.0,
                       iterations=50, tolerance=1e-14, b_only=True)
    np.testing.assert_array_equal(b_only.pose6, held)
    assert np.abs(b_only.b - truth_b).max() > 0.01 * spread.max()
    # a shift the basis cannot hold: b lowers the error a little (measured 0.147 px from 0.159), the pose not at all
    assert 0.5 * start_px < b_only.rmse_px < 0.97 * start_px, (b_only.rmse_px, start_px)
    with pytest.raises(ValueError, match="rigid_only"):
        fit_frame(cams, x0, basis, spread, landmarks, points, np.ones((6, 68)), held, truth_b, rigid_only=True,
                  b_only=True)


def test_a_solve_restarted_where_it_ended_tries_no_step(model, monkeypatch):
    """Levenberg-Marquardt ends where its model promises less than the tolerance: restarted at its own end, a solve
    evaluates the cost once and tries no step (a step that E_img's interpolated gradient refuses was once retried
    at every damping up to the cap, a dozen evaluations of the full objective for nothing)."""
    import stages.track.solve as solve

    x0, basis, landmarks, spread = model
    cams = _cameras()
    rng = np.random.default_rng(4)
    truth_pose, truth_b = np.array([0.0, 0.01, -0.01, -0.1, 0.15, 0.0]), spread * rng.normal(size=15)
    points = np.stack([c.project(posed_mesh(x0, basis, truth_pose, truth_b, landmarks)) for c in cams])
    points += rng.normal(scale=0.5, size=points.shape)
    start = rigid_start(x0[landmarks], posed_mesh(x0, basis, truth_pose, truth_b, landmarks))
    calls = []
    block = solve._landmark_block
    monkeypatch.setattr(solve, "_landmark_block", lambda *args: calls.append(1) or block(*args))
    first = fit_frame(cams, x0, basis, spread, landmarks, points, np.ones((6, 68)), start, np.zeros(15))
    evaluations = len(calls)
    calls.clear()
    again = fit_frame(cams, x0, basis, spread, landmarks, points, np.ones((6, 68)), first.pose6, first.b)
    assert first.converged and evaluations >= 3  # from the rigid start, b at 0, it takes steps
    assert again.converged and again.iterations == 1 and len(calls) == 1
    np.testing.assert_array_equal(again.pose6, first.pose6)
    np.testing.assert_array_equal(again.b, first.b)


def test_one_camera_of_noise_leaves_the_errors_within_twice_the_clean_ones(model):
    """Landmark noise of 1 px in every camera; then one camera replaced by garbage and given the confidence
    the landmarks stage gives an outlier view (zero), and as a harder case its full weight (Huber alone)."""
    x0, basis, landmarks, spread = model
    cams = _cameras()
    rng = np.random.default_rng(1)
    truth_pose = np.array([0.0, 0.01, -0.01, -0.1, 0.15, 0.0])
    truth_b = spread * rng.normal(size=15)
    world = posed_mesh(x0, basis, truth_pose, truth_b, landmarks)
    points = np.stack([c.project(world) for c in cams]) + rng.normal(scale=1.0, size=(6, 68, 2))
    start = rigid_start(x0[landmarks], world)

    def vertex_error(confidence, pts) -> float:
        fit = fit_frame(cams, x0, basis, spread, landmarks, pts, confidence, start, np.zeros(15), gamma=1.0)
        return float(np.sqrt(((posed_mesh(x0, basis, fit.pose6, fit.b) - posed_mesh(x0, basis, truth_pose, truth_b)) ** 2)
                             .sum(1).mean()))

    clean = vertex_error(np.ones((6, 68)), points)
    corrupted = points.copy()
    corrupted[2] = rng.uniform([0, 0], [640, 480], size=(68, 2))
    weighted = np.ones((6, 68))
    weighted[2] = 0.0
    print(f"vertex RMS clean {clean * 1000:.3f} mm, outlier camera at zero weight {vertex_error(weighted, corrupted) * 1000:.3f} "
          f"mm, at full weight {vertex_error(np.ones((6, 68)), corrupted) * 1000:.3f} mm")
    assert vertex_error(weighted, corrupted) < 2 * clean
    assert vertex_error(np.ones((6, 68)), corrupted) < 4 * clean  # Huber bounds what the garbage can pull


def test_tiny_preset_track_end_to_end(tiny):
    from stages.track.artifact import TrackArtifact

    m = json.loads((tiny.artifact("track") / "manifest.json").read_text())["metrics"]
    print("tiny track:", m)
    assert m["tracked_frac"] == 1.0 and m["converged_frac"] > 0.95
    assert m["landmark_rmse_px"] < 2.5
    # the tiny preset's landmarks are coarse (12 training faces, six cameras in one ring: about 1.8 px); measured
    # 0.55 deg, 0.90 mm, 1.31 mm with the default E_img, both at a blur of 0.5 px, b refined at weight 9, halfway to the level of
    # the landmarks (0.60, 0.69, 1.32 as the full solve came; all the way 0.53, 1.27, 1.59: coarse landmarks give a
    # coarse level; the targets are for the demo, where the level brings the vertices closer); landmarks
    # alone leave about 2.9 mm on speech01's frames 16-31 (below)
    assert m["rot_err_deg"] < 1.0 and m["trans_err_mm"] < 1.5 and m["vertex_rmse_mm"] < 2.0
    assert m["unleveled_vertex_rmse_mm"] < 2.0 and m["level_shift_mm"] > 0  # the level was taken, and its figures kept
    # the procedural rig's tongue component moves nothing on the face surface: scored apart from blend_rmse
    assert m["blend_components_hidden"] == 1 and m["blend_components"] + 1 <= 15
    assert m["basis_floor_mm"] < 0.1  # the procedural rig's 16 targets are nearly spanned by 15 components
    # the weights' floor: what an exact observer of the skin misses where the skin does not show the basis (the
    # tongue's direction, which carries some of components 0, 7 and 8): measured 0.051 on the demo, 0.056 here
    assert 0 < m["blend_floor"] < 0.5 * m["blend_rmse"]
    art = TrackArtifact.load(tiny.artifact("track"))
    session = json.loads((tiny.artifact("capture") / "session.json").read_text())
    assert art.takes == session["takes"] and art.components == 15
    take = art.take("speech01")
    assert take.pose.shape == (session["takes"]["speech01"], 6) and take.b.shape == (session["takes"]["speech01"], 15)
    assert take.tracked.all() and not take.interpolated.any()
    # the stage's tracks carry their landmark fits and sit at their level: no offset is left against them
    from stages.track.level import level_offset

    assert np.isfinite(take.pose_landmarks).all() and take.b_landmarks.shape == take.b.shape
    left_pose, _ = level_offset([art.take(name) for name in art.takes])  # halfway: half the offset is left
    taken_mm = m["level_trans_mm"] / 1000
    assert np.linalg.norm(left_pose[:3]) == pytest.approx(taken_mm, rel=1e-3)  # the default share, 0.5
    assert np.abs(take.pose - take.pose_landmarks).max() > 1e-5  # E_img's motion kept: not the landmark fits


def test_the_level_takes_the_mean_offset_from_the_landmark_fits_off_every_solved_frame():
    """level_offset and apply_level: the full solve made of each frame's landmark fit moved by a fixed transform in
    the model's frame (0.1 mm, 0.06 deg) and the weights by a fixed shift, plus weights' motion of its own that
    averages zero. The offset comes back to rounding, the levelled poses are the landmark fits', the weights keep
    their own motion; interpolated frames take no part in the mean, untracked ones stay NaN; per take, each take's
    own offset."""
    from calibration.poses import pose6_from_T
    from stages.track.artifact import TakeTrack
    from stages.track.level import apply_level, level_metrics, level_offset, level_tracks

    rng = np.random.default_rng(5)
    offset_pose = np.array([0.1e-3, -0.08e-3, 0.05e-3, 0.6e-3, -0.5e-3, 0.3e-3])
    offset_b = rng.normal(scale=0.01, size=15)

    def take(n: int, pose6: np.ndarray, b_shift: np.ndarray) -> TakeTrack:
        pose_l = np.concatenate([rng.normal(scale=0.01, size=(n, 3)) + [0.0, 0.0, 1.0], rng.normal(scale=0.2, size=(n, 3))], 1)
        b_l = rng.normal(scale=0.02, size=(n, 15))
        motion = rng.normal(scale=0.005, size=(n, 15))
        motion -= motion[2:].mean(axis=0)  # frames 0 and 1 are interpolated and untracked below
        pose_full = pose6_from_T(T_from_pose6(pose_l) @ T_from_pose6(pose6))  # the landmark fit, moved in its frame
        track = TakeTrack(pose_full, b_l + b_shift + motion, np.zeros(n), np.zeros((n, 2)), np.zeros(n, np.int16),
                          np.ones(n, bool), np.ones(n, bool), np.zeros(n, bool), pose_l, b_l)
        track.interpolated[0] = True  # bridged: its landmark fit is NaN and its pose anything
        track.pose_landmarks[0], track.b_landmarks[0], track.pose[0] = np.nan, np.nan, 5.0
        track.tracked[1], track.pose[1], track.b[1] = False, np.nan, np.nan
        return track, motion

    a, motion_a = take(40, offset_pose, offset_b)
    found_pose, found_b = level_offset([a])
    assert np.allclose(found_pose, offset_pose, atol=1e-12) and np.allclose(found_b, offset_b, atol=1e-12)
    levelled = apply_level(a, (found_pose, found_b))
    assert np.allclose(levelled.pose[2:], a.pose_landmarks[2:], atol=1e-12)
    assert np.allclose(levelled.b[2:], a.b_landmarks[2:] + motion_a[2:], atol=1e-12)
    assert np.isnan(levelled.pose[1]).all() and not np.allclose(levelled.pose[0], a.pose[0])
    assert np.allclose(a.pose[2:], apply_level(a, (np.zeros(6), np.zeros(15))).pose[2:], atol=1e-15)  # a copy, a kept

    b, _ = take(30, -offset_pose, -offset_b)  # a take whose offset is the opposite: per recording they cancel by weight
    tracks, offsets = level_tracks({"a": a, "b": b}, "take")
    assert np.allclose(offsets["b"][0], -offset_pose, atol=1e-12) and np.allclose(tracks["b"].pose[2:], b.pose_landmarks[2:])
    half, offsets = level_tracks({"a": a, "b": b}, "take", 0.5)  # halfway between the two levels
    assert np.allclose(offsets["a"][0], offset_pose / 2, atol=1e-12) and np.allclose(offsets["a"][1], offset_b / 2)
    assert np.allclose(half["a"].b[2:], a.b_landmarks[2:] + motion_a[2:] + offset_b / 2, atol=1e-12)
    _, offsets = level_tracks({"a": a, "b": b}, "recording")
    assert np.allclose(offsets["a"][0], (38 - 28) / 66 * offset_pose, atol=1e-9) and offsets["a"] is offsets["b"]
    size = level_metrics({"a": (offset_pose, np.zeros(15))}, np.zeros((3, 3)), np.zeros((15, 3, 3)))
    assert size["level_trans_mm"] == pytest.approx(np.linalg.norm(offset_pose[:3]) * 1000)
    assert size["level_rot_deg"] == pytest.approx(np.degrees(np.linalg.norm(offset_pose[3:])))


def _smooth_image(rng: np.random.Generator, width: int = 640, height: int = 480) -> np.ndarray:
    import cv2

    coarse = rng.uniform(0, 255, (height // 16, width // 16)).astype(np.float32)
    return np.clip(cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def _image_term(rng: np.random.Generator, n_cameras: int, blur_px: float):
    """Cameras, every other vertex of the model fixture as samples, and a PhotometricTerm over smooth random images
    at that blur, every sample seen by every camera."""
    from stages.track.photometric import PhotometricTerm

    cameras = _cameras(n_cameras)
    samples = np.arange(0, 200, 2)
    term = PhotometricTerm(cameras, [_smooth_image(rng) for _ in cameras], samples, 1.0, 0.02, 2.0)
    term.set_blur(blur_px)
    term.visible = np.ones((len(cameras), len(samples)))
    return cameras, samples, term


@pytest.mark.parametrize("reference", ["views", "neutral"])
def test_photometric_jacobian_matches_finite_differences(model, reference):
    from stages.mesh_geometry import vertex_normals
    from stages.track.photometric import NeutralReference

    x0, basis, _, spread = model
    rng = np.random.default_rng(5)
    cameras, samples, term = _image_term(rng, 4, 4.0)
    pose, b = np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.05]), spread * rng.normal(size=15)
    world, J_world = posed_mesh(x0, basis, pose, b, samples, jacobian=True)
    if reference == "neutral":  # the reference: these images at another shape, so that the residuals are not zero
        term.faces = rng.integers(0, len(x0), (300, 3))  # any triangles: the shading ratio's normals
        elsewhere = posed_mesh(x0, basis, pose, b + spread * rng.normal(size=15))
        term.neutral = NeutralReference({4.0: term._grey(elsewhere[samples], False)[0][..., 0]}, term.visible.copy(),
                                        vertex_normals(elsewhere, term.faces)[samples])
    term.set_reference(posed_mesh(x0, basis, pose, b))
    r, G, _ = term.residuals(world, True)
    J = np.einsum("kpi,pid->kpd", G, J_world).reshape(-1, J_world.shape[-1])  # the chain rule fit_frame applies
    eps = 1e-6
    for k in (0, 2, 4, 6, 12, 20):
        step = np.zeros(21)
        step[k] = eps
        hi = term.residuals(posed_mesh(x0, basis, perturbed(pose, step), b + step[6:], samples), False)[0]
        lo = term.residuals(posed_mesh(x0, basis, perturbed(pose, -step), b - step[6:], samples), False)[0]
        numeric = (hi - lo).ravel() / (2 * eps)
        # the Jacobian uses the Sobel gradient of the blurred image, the residual its bilinear interpolant:
        # on a smooth image they agree to a few per cent (a wrong chain rule or scale would be off by far more)
        assert np.median(np.abs(numeric - J[:, k])) < 0.05 * np.median(np.abs(J[:, k])), k


def test_photometric_samples_are_reused_only_at_the_same_points_planes_and_cameras(model):
    """`_grey` hands back its last result where a solve asks again at the same points (its first evaluation, where
    the references were just set): over the same planes and cameras, and with the Jacobians where they are asked
    for; anything else samples afresh, and a reused sampling equals a fresh one."""
    from stages.track.photometric import PhotometricTerm

    x0, basis, _, spread = model
    cameras, samples, term = _image_term(np.random.default_rng(6), 3, 2.0)
    points = posed_mesh(x0, basis, np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.05]), spread, samples)
    plain = term._grey(points, False)
    assert plain[1] is None and term._grey(points, False) is plain
    with_jacobian = term._grey(points, True)  # the memo has none: sampled again
    assert with_jacobian is not plain and with_jacobian[1] is not None
    np.testing.assert_array_equal(with_jacobian[0], plain[0])
    assert term._grey(points, False) is with_jacobian and term._grey(points.copy(), True) is with_jacobian
    moved = term._grey(points + 1e-9, True)
    assert moved is not with_jacobian and not np.array_equal(moved[0], with_jacobian[0])
    fewer = np.array([True, False, True])
    assert term._grey(points, True, fewer) is not term._grey(points, True)
    term.set_blur(1.0)
    reblurred = term._grey(points, True)
    assert not np.array_equal(reblurred[0], with_jacobian[0])
    fresh = PhotometricTerm(cameras, term.gray, samples, 1.0, 0.02, 2.0)
    fresh.set_blur(1.0)
    fresh.visible = term.visible
    np.testing.assert_array_equal(fresh._grey(points, True)[0], reblurred[0])


def test_sample_normal_equations_equal_the_dense_product():
    """E_img's normal equations summed per sample point first (3 x 3 blocks) equal J^T W J and J^T W r of the full
    Jacobian, G times the point's J_world; unused residuals (weight 0, NaN where a point did not project) count
    for nothing."""
    from stages.track.solve import _normal_equations, _sample_normal_equations

    rng = np.random.default_rng(11)
    K, P, D = 7, 40, 21
    r, G, J_world = rng.normal(size=(K, P)), rng.normal(size=(K, P, 3)), rng.normal(size=(P, 3, D))
    w = rng.uniform(0, 2, (K, P)) * (rng.uniform(size=(K, P)) > 0.3)
    r[w == 0], G[w == 0] = np.nan, np.nan
    J = np.einsum("kpi,pid->kpd", G, J_world).reshape(-1, 1, D)
    H_dense, g_dense = _normal_equations(r.reshape(-1, 1), J, w.ravel())
    w[w == 0] = np.where(rng.uniform(size=(w == 0).sum()) < 0.5, np.nan, 0.0)  # _robust's weight of a NaN residual
    H, g = _sample_normal_equations(r, G, w, J_world)
    np.testing.assert_allclose(H, H_dense, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(g, g_dense, rtol=1e-10, atol=1e-9)
    assert np.abs(H).max() > 1 and np.isfinite(H).all()


def test_summed_terms_sample_one_set_of_planes_as_each_term_alone_would(model):
    """image_reference both: SummedTerms blurs each camera once, over the union of its terms' regions, and samples it
    once per evaluation; each term's residuals, Jacobians and weights are still those it gives alone over its own
    region, bit for bit, also where the terms see different samples and a camera only one of them uses."""
    from stages.mesh_geometry import vertex_normals
    from stages.track.photometric import NeutralReference, PhotometricTerm, SummedTerms

    x0, basis, _, spread = model
    rng = np.random.default_rng(8)
    cameras = _cameras(4)
    images = [_smooth_image(rng) for _ in cameras]
    samples = np.arange(0, 200, 2)
    faces = rng.integers(0, len(x0), (300, 3))
    pose, b = np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.05]), spread * rng.normal(size=15)
    world = posed_mesh(x0, basis, pose, b)
    pixels = np.stack([cam.project(world)[samples] for cam in cameras])
    seen = np.ones((len(cameras), len(samples)))
    seen[:3, 80:] = 0  # the last 20 samples in the last camera only: the cameras against each other drop them
    neutral_seen = seen.copy()
    neutral_seen[0] = 0  # at the neutral frame: no sample in the first camera, the second half elsewhere
    neutral_seen[:, :len(samples) // 2] = 0
    elsewhere = posed_mesh(x0, basis, pose, b + spread * rng.normal(size=15))

    def terms() -> tuple[PhotometricTerm, PhotometricTerm]:
        views = PhotometricTerm(cameras, images, samples, 3.0, 0.02, 2.0)
        neutral = PhotometricTerm(cameras, images, samples, 3.0, 0.02, 2.0)
        neutral.set_blur(1.5)
        values = neutral._grey(elsewhere[samples], False, np.ones(len(cameras), bool))[0][..., 0]
        neutral.neutral = NeutralReference({1.5: values}, neutral_seen, vertex_normals(elsewhere, faces)[samples])
        for term in (views, neutral):
            term.set_visibility(world, faces, (seen, pixels))
        return views, neutral

    moved = posed_mesh(x0, basis, pose, b + 0.3 * spread, samples), True
    alone = []
    for term in terms():
        term.set_blur(1.5)
        term.set_reference(world)
        alone.append(term.residuals(*moved))
    summed = SummedTerms(list(terms()))
    summed.set_blur(1.5)
    summed.set_reference(world)
    assert all(term.planes is summed.terms[0].planes for term in summed.terms)
    own = terms()[0]
    own.set_blur(1.5)
    assert summed.terms[0].regions[3] != own.regions[3]  # in the last camera the union holds more than views' own
    r, G, w = summed.residuals(*moved)
    assert np.array_equal(w, np.concatenate([part[2] for part in alone]))
    used = w > 0
    assert 0.3 < used.mean() < 0.9  # the two terms see different observations
    np.testing.assert_array_equal(r[used], np.concatenate([part[0] for part in alone])[used])
    np.testing.assert_array_equal(G[used], np.concatenate([part[1] for part in alone])[used])
    summed.set_weight(9.0)  # b_refine_weight's last solve: every term at the new weight, the residuals as they were
    r9, _, w9 = summed.residuals(*moved)
    np.testing.assert_array_equal(w9, 3.0 * w)
    np.testing.assert_array_equal(r9, r)


def test_shading_ratio_recovers_the_gains_and_the_light_of_turned_normals():
    """Against a neutral frame, each camera's samples are its neutral grey levels times its gain times the change
    of a Lambertian shading as the normals turn: shading_ratio recovers both from the values alone."""
    from calibration.poses import R_from_axis_angle
    from stages.track.photometric import shading_ratio

    rng = np.random.default_rng(8)
    cameras, points = 4, 500
    normals0 = rng.normal(size=(points, 3))
    normals0 /= np.linalg.norm(normals0, axis=1, keepdims=True)
    normals = normals0 @ R_from_axis_angle(np.radians([4.0, -3.0, 2.0])).T  # the head turned by a few degrees
    light = np.array([0.6, -0.4, 1.1])
    gain = np.array([0.9, 1.1, 1.0, 1.05])
    reference = rng.uniform(0.2, 0.8, (cameras, points))
    shading = 1 + (normals - normals0) @ light
    values = gain[:, None] * reference * shading[None] + rng.normal(0, 1e-4, (cameras, points))
    weights = (rng.uniform(size=(cameras, points)) > 0.3).astype(float)  # each camera sees 70 % of the samples
    values[weights == 0] = 5.0  # what a camera does not see must not count
    found_gain, found_shading = shading_ratio(values, reference, weights, normals0, normals)
    np.testing.assert_allclose(found_gain, gain, rtol=1e-3)
    np.testing.assert_allclose(found_shading, shading, atol=1e-3)
    assert np.abs(shading - 1).max() > 0.05  # a change the gains alone could not explain


def test_the_border_is_the_edges_of_one_face_and_a_seam_is_not_one_through_the_weld():
    from stages.mesh_geometry import split_seams
    from stages.track.photometric import border_vertices

    tetrahedron = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert not border_vertices(tetrahedron, 4).any()  # closed
    assert border_vertices(tetrahedron[:3], 4).tolist() == [True, False, True, True]  # face 0 3 2 taken off: its rim
    # a UV per corner: each face its own three vertices, every edge a seam
    source, split, _ = split_seams(tetrahedron, np.arange(24, dtype=float).reshape(4, 3, 2), 4)
    assert len(source) == 12 and border_vertices(split, len(source)).all()
    assert not border_vertices(source[split], len(source)).any()  # on the weld the seams close again


def test_image_samples_leave_out_the_lips_rim(tiny):
    """The procedural head's mesh ends at the lips' inner rim, which the weights move: E_img's samples are drawn
    from the rest (docs/stages/track.md, "Samples on the mesh's border")."""
    from stages.facemodel.model import FaceModel
    from stages.track.photometric import border_vertices, model_samples, sample_vertices

    model = FaceModel.load(tiny.artifact("facemodel") / "model.npz")
    border = border_vertices(model.welded_faces, len(model.x0))
    anywhere = sample_vertices(model.basis, model.spread, 1000, weld=model.weld)
    samples = model_samples(model, 1000)  # the stage's
    inner_lips = model.x0[model.landmarks[60:68]]
    rim = np.flatnonzero(border)[np.linalg.norm(model.x0[border][:, None] - inner_lips[None], axis=-1).min(1) < 0.005]
    assert len(rim) >= 20 and np.isin(rim, anywhere).sum() >= 10  # the rim moves: without the faces it is sampled
    assert not border[samples].any() and len(samples) == len(anywhere)


def test_visibility_hides_what_lies_behind_and_what_faces_away():
    from stages.visibility import camera_view

    camera = _cameras(1)[0]
    # two parallel square grids facing the camera, 5 cm apart; the front one covers the middle of the back one
    n = 60
    u, v = np.meshgrid(np.linspace(-0.1, 0.1, n), np.linspace(-0.1, 0.1, n))
    axis = camera.centre / np.linalg.norm(camera.centre)
    side = np.cross(axis, [0, 1, 0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    grid = (u.ravel()[:, None] * side + v.ravel()[:, None] * up)
    quads = np.arange(n * n).reshape(n, n)
    a, b_, c, d = quads[:-1, :-1].ravel(), quads[:-1, 1:].ravel(), quads[1:, 1:].ravel(), quads[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b_, c], 1), np.stack([a, c, d], 1)])
    back, front = grid - 0.05 * axis, 0.5 * grid
    vertices = np.concatenate([back, front])
    all_faces = np.concatenate([faces, faces + n * n])
    normals = np.tile(axis, (len(vertices), 1))
    view = camera_view(camera, vertices, all_faces, vertices, normals)
    behind = np.linalg.norm(u.ravel()[:, None] * [1, 0] + v.ravel()[:, None] * [0, 1], axis=1) < 0.03
    assert view.visible[n * n:].all()  # the front grid
    assert not view.visible[:n * n][behind].any()  # the back grid behind the front one
    assert view.visible[:n * n][np.maximum(np.abs(u), np.abs(v)).ravel() > 0.08].mean() > 0.95  # its rim
    away = camera_view(camera, vertices, all_faces, vertices, -normals)
    assert not away.visible.any()


def test_image_term_lowers_the_vertex_error_of_landmarks_only(tiny):
    """The tiny preset's tracked chunk (objective full, the default) against a landmarks-only solve of the
    same frames from the same landmarks: E_img must lower the vertex error."""
    from calibration.exports import read_cameras_json
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.ground_truth import ground_truth
    from stages.landmarks.artifact import LandmarksArtifact
    from stages.track.artifact import TrackArtifact
    from stages.track.params import TrackParams
    from stages.track.scoring import score_track, take_truth
    from stages.track.solve import Tracker

    capture = tiny.artifact("capture")
    session = Session.load(capture)
    cameras = read_cameras_json(tiny.artifact("calibrate") / "cameras.json", session.cameras)
    model = FaceModel.load(tiny.artifact("facemodel") / "model.npz")
    take, frames = "speech01", np.arange(16, 32)
    lm = LandmarksArtifact.load(tiny.artifact("landmarks")).take(take)
    truth = take_truth(ground_truth(capture), capture / "rig", take, frames, cameras, model)
    landmarks_only = Tracker.from_params(cameras, model, TrackParams()).track(lm.points[frames], lm.confidence[frames],
                                                                              lm.points3d[frames])
    full = TrackArtifact.load(tiny.artifact("track")).take(take)
    errors = {}
    for name, track in (("landmarks", landmarks_only), ("full", full.slice(frames))):
        scores = score_track(truth, model, track)
        errors[name] = float(np.sqrt(np.mean(scores["vertex_rmse_mm"] ** 2)))
    print("tiny vertex_rmse_mm, frames 16-31:", errors)
    assert errors["full"] < 0.9 * errors["landmarks"]


def test_image_term_against_the_neutral_frame_lowers_the_vertex_error_of_landmarks_only(tiny):
    """E_img in the paper's form (`image_reference: neutral`): each camera against itself at the take's neutral
    frame, registered first, on tiny's chunk; it must lower the vertex error of a landmarks-only solve, alone and
    summed with the cameras against each other (`both`, the stage's default)."""
    from dataclasses import replace

    from calibration.exports import read_cameras_json
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.ground_truth import ground_truth
    from stages.landmarks.artifact import LandmarksArtifact
    from stages.track import _grey_frame
    from stages.track.artifact import TrackArtifact
    from stages.track.params import TrackParams
    from stages.track.photometric import model_samples
    from stages.track.scoring import score_track, take_truth
    from stages.track.solve import ImageTerm, Tracker

    capture = tiny.artifact("capture")
    session = Session.load(capture)
    cameras = read_cameras_json(tiny.artifact("calibrate") / "cameras.json", session.cameras)
    model = FaceModel.load(tiny.artifact("facemodel") / "model.npz")
    p = TrackParams(image_reference="neutral")
    take, frames = "speech01", np.arange(16, 32)
    lm = LandmarksArtifact.load(tiny.artifact("landmarks")).take(take)
    samples = model_samples(model, p.image_samples)
    gray = [[_grey_frame(capture, take, c, f) for c in session.cameras] for f in frames]
    image = ImageTerm.from_params(gray, model.welded_faces, samples, p)
    n = p.neutral_frame
    tracker = Tracker.from_params(cameras, model, p)
    neutral_track, image.neutral = tracker.register_neutral(
        lm.points[n], lm.confidence[n], lm.points3d[n], [_grey_frame(capture, take, c, n) for c in session.cameras], image)
    assert neutral_track.converged[0] and image.neutral.seen.shape == (len(cameras), len(samples))
    views_per_sample = (image.neutral.seen > 0).sum(axis=0)
    assert (views_per_sample != 1).all() and views_per_sample.max() >= 3  # a reference needs two views at the frame
    args = (lm.points[frames], lm.confidence[frames], lm.points3d[frames])
    truth = take_truth(ground_truth(capture), capture / "rig", take, frames, cameras, model)
    errors = {}
    views = tracker.track(*args, replace(image, neutral=None))  # the cameras against each other alone
    both = TrackArtifact.load(tiny.artifact("track")).take(take).slice(frames)  # the stage's default, both
    for name, track in (("landmarks", tracker.track(*args)), ("neutral", tracker.track(*args, image)), ("views", views),
                        ("both", both)):
        scores = score_track(truth, model, track)
        errors[name] = float(np.sqrt(np.mean(scores["vertex_rmse_mm"] ** 2)))
    print("tiny vertex_rmse_mm, frames 16-31, against the neutral frame:", errors)
    # measured 2.94 mm landmarks only, 2.04 for the cameras against each other, 1.48 against the neutral frame, 1.14 both
    # with b refined at weight 9 (2.06, 1.44, 1.28 without; at the blur of 1.5 px before: 1.86, 0.99, 1.14; tiny's
    # landmarks are 1.8 px off, where a wider blur pays)
    assert errors["neutral"] < 0.85 * errors["landmarks"] and errors["neutral"] < 0.9 * errors["views"]
    assert errors["both"] < 0.85 * errors["landmarks"]


def test_huber_scales_give_a_solve_each_and_the_b_alone_solve_its_own(tiny):
    """image_huber: a solve of pose and weights at each scale, so that two equal scales are two rounds, to the bit;
    b_refine_huber reaches the last solve of b alone and nothing before it: on one frame of tiny (the cameras
    against each other, so that no neutral registration runs b's solve as well), the pose is the same to the bit
    whatever that scale, and b is not."""
    from pydantic import ValidationError

    from calibration.exports import read_cameras_json
    from stages.capture.session import Session
    from stages.facemodel.model import FaceModel
    from stages.landmarks.artifact import LandmarksArtifact
    from stages.track import _grey_frame
    from stages.track.params import TrackParams
    from stages.track.photometric import model_samples
    from stages.track.solve import ImageTerm, Tracker

    assert TrackParams(image_huber=1.5).image_huber == [1.5]  # one scale, as the stage took it before
    for bad in ([], [2.0, 0.0]):
        with pytest.raises(ValidationError, match="image_huber"):
            TrackParams(image_huber=bad)
    capture = tiny.artifact("capture")
    session = Session.load(capture)
    cameras = read_cameras_json(tiny.artifact("calibrate") / "cameras.json", session.cameras)
    model = FaceModel.load(tiny.artifact("facemodel") / "model.npz")
    lm = LandmarksArtifact.load(tiny.artifact("landmarks")).take("speech01")
    frame = 20
    gray = [[_grey_frame(capture, "speech01", c, frame) for c in session.cameras]]

    def track(**params):
        p = TrackParams(image_reference="views", **params)
        image = ImageTerm.from_params(gray, model.welded_faces, model_samples(model, p.image_samples), p)
        return Tracker.from_params(cameras, model, p).track(lm.points[[frame]], lm.confidence[[frame]],
                                                            lm.points3d[[frame]], image)

    twice = track(image_huber=[2.0, 2.0])
    rounds = track(image_huber=[2.0], image_rounds=2)
    np.testing.assert_array_equal(twice.pose, rounds.pose)
    np.testing.assert_array_equal(twice.b, rounds.b)
    assert not np.array_equal(track(image_huber=[2.0, 0.5]).pose, track(image_huber=[2.0]).pose)
    by_scale = {scale: track(image_huber=[2.0, 0.5], b_refine_huber=scale) for scale in (0.5, 2.0, 8.0)}
    for scale in (2.0, 8.0):
        np.testing.assert_array_equal(by_scale[scale].pose, by_scale[0.5].pose)
        assert np.abs(by_scale[scale].b - by_scale[0.5].b).max() > 1e-3 * model.spread.min(), scale


def test_a_neutral_frame_past_the_take_fails_with_its_name(tiny_copy, tmp_path):
    from conftest import facestudio, tiny_variant

    path = tiny_variant(tmp_path / "neutral.yaml", lambda doc: doc["params"].update(
        track={"image_reference": "neutral", "neutral_frame": 5000}))
    proc = facestudio("run", "--dataset", str(path), "--store", str(tiny_copy.store), "--until", "track", check=False)
    assert proc.returncode != 0
    assert "neutral_frame 5000 is past the end of take" in proc.stdout + proc.stderr


def test_blend_rmse_scores_the_components_the_cameras_see():
    """component_errors: errors in units of each component's spread over the recording; a component that hardly
    moves is not scored, one that moves mostly what no camera sees (surface share < 0.5) counts in blend_rmse_all
    only."""
    from stages.track.scoring import component_errors

    rng = np.random.default_rng(0)
    truth = rng.normal(0, 1, (400, 4)) * np.array([2.0, 1.0, 0.5, 1e-4])
    b = truth + rng.normal(0, 1, truth.shape) * np.array([0.2, 0.1, 0.5, 0.0])  # 0.1, 0.1 and 1.0 spreads off
    surface = np.array([1.0, 0.9, 0.02, 1.0])  # the third component moves the tongue
    blend = component_errors(b, truth, surface)
    assert blend["used"].tolist() == [True, True, True, False]
    assert blend["seen"].tolist() == [True, True, False, False]
    np.testing.assert_allclose(blend["rms"][:3], [0.1, 0.1, 1.0], rtol=0.1)
    assert np.all(np.abs(blend["bias"][:3]) < 0.1)
    everything = component_errors(b, truth, None)
    assert everything["seen"].tolist() == [True, True, True, False]


def test_the_surface_observer_keeps_what_the_skin_shows_and_takes_the_prior_where_it_shows_nothing():
    """surface_observer (blend_floor): with every vertex on the skin it returns the basis' projection; with a
    direction of the basis that moves only the inside (as the tongue's does), it matches the deformation over the skin
    exactly, errs only along that direction, and there takes the least prior: the limit of the tracker's objective
    (landmark-like data on the skin with the prior sum (b_j / s_j)^2) as the data's noise goes to zero."""
    from stages.facemodel.model import FaceModel
    from stages.track.scoring import surface_observer

    rng = np.random.default_rng(3)
    n, inside = 40, 10
    raw = rng.normal(size=(3, n, 3))
    raw[2, : n - inside] = -raw[1, : n - inside]  # components 1 and 2 move the skin in opposite ways
    q = np.linalg.qr(raw.reshape(3, -1).T)[0].T  # orthonormal over every vertex: the skin still misses one direction
    model = FaceModel(x0=rng.normal(size=(n, 3)), basis=q.reshape(3, n, 3), singular_values=np.array([3.0, 2.0, 1.0]),
                      faces=np.zeros((0, 3), int), uvs=np.zeros((n, 2)), landmarks=np.zeros(68, int),
                      roi=(0.0, 0.0, 1.0, 1.0), target_names=["a"], weld=np.arange(n))
    b_true = rng.normal(size=(5, 3))
    delta = np.tensordot(b_true, model.basis, axes=1)
    np.testing.assert_allclose(surface_observer(model, np.ones(n, bool), delta), b_true, atol=1e-12)
    skin = np.arange(n) < n - inside
    b = surface_observer(model, skin, delta)
    np.testing.assert_allclose(np.tensordot(b, model.basis, axes=1)[:, skin], delta[:, skin], atol=1e-12)
    hidden = np.linalg.svd(model.basis[:, skin].reshape(3, -1).T)[2][-1]
    error = b - b_true
    np.testing.assert_allclose(error - np.outer(error @ hidden, hidden), 0, atol=1e-12)  # along the hidden direction
    assert np.abs(error @ hidden).min() > 1e-3  # and the prior's choice there is not the truth's
    sigma = 1e-6  # the tracker's objective with data this exact: its least-squares solution
    design = np.vstack([model.basis[:, skin].reshape(3, -1).T / sigma, np.diag(1 / model.spread)])
    for frame in range(len(b_true)):
        data = np.concatenate([delta[frame, skin].ravel() / sigma, np.zeros(3)])
        np.testing.assert_allclose(b[frame], np.linalg.lstsq(design, data, rcond=None)[0], atol=1e-8)


def test_photometric_planes_over_the_seen_samples_give_the_whole_images_residuals():
    """set_blur keeps each camera's planes over the box of the samples it sees (plus the blur's reach): the
    residuals and Jacobian are those of planes over the whole images, to the bit."""
    from stages.track.photometric import PhotometricTerm

    # a cap of a 10-cm sphere facing the cameras, as a grid of triangles, and smooth random deformations
    n = 30
    u, v = np.meshgrid(np.linspace(-0.8, 0.8, n), np.linspace(-0.8, 0.8, n))
    x0 = 0.1 * np.stack([np.sin(u) * np.cos(v), np.sin(v), np.cos(u) * np.cos(v)], axis=-1).reshape(-1, 3)
    ids = np.arange(n * n).reshape(n, n)
    quads = np.stack([ids[:-1, :-1], ids[:-1, 1:], ids[1:, 1:], ids[1:, :-1]], axis=-1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    rng = np.random.default_rng(6)
    basis = np.linalg.qr(rng.normal(size=(3 * n * n, 15)))[0].T.reshape(15, n * n, 3)
    spread = np.full(15, 0.01)
    cameras = _cameras(4)
    samples = np.arange(0, len(x0), 7)
    images = [_smooth_image(rng) for _ in cameras]
    pose, b = np.zeros(6), spread * rng.normal(size=15)
    world = posed_mesh(x0, basis, pose, b, samples)
    results = []
    for crop in (True, False):
        term = PhotometricTerm(cameras, images, samples, 1.0, 0.02, 2.0)
        term.set_visibility(posed_mesh(x0, basis, pose, b), faces)
        if not crop:
            term.seen_boxes = []
        term.set_blur(1.5)
        term.set_reference(posed_mesh(x0, basis, pose, b))
        results.append(term.residuals(world, True))
        if crop:
            area = sum((x1 - x0_) * (y1 - y0) for x0_, y0, x1, y1 in filter(None, term.regions))
            assert area < 0.6 * sum(g.size for g in images)  # the crop is what saves the time
            assert (term.visible > 0).sum() > 0.3 * term.visible.size
    for cropped, whole in zip(*results):
        np.testing.assert_array_equal(cropped, whole)
