"""docs/conventions.md, checked: pose6 and OpenCV's (rvec, tvec) orders, T_a_b composition, the camera frame,
and the synthetic ground truth read with the same functions."""

from __future__ import annotations

import cv2
import numpy as np

from calibration.poses import (
    R_from_axis_angle,
    T_from_pose6,
    T_from_rt6,
    T_from_rvec_tvec,
    axis_angle_from_R,
    pose6_from_T,
    rt6_from_T,
    rvec_tvec_from_T,
    transform_points,
)

QUARTER_TURN_Z = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])


def _random_pose6(rng: np.random.Generator, n: int) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    angle = rng.uniform(0, np.pi - 1e-3, n)  # axis-angle is unique below a half turn
    return np.hstack([rng.uniform(-2, 2, (n, 3)), axis / np.linalg.norm(axis, axis=1, keepdims=True) * angle[:, None]])


def test_pose6_round_trip_one_and_many():
    poses = _random_pose6(np.random.default_rng(0), 50)
    T = T_from_pose6(poses)
    assert T.shape == (50, 4, 4)
    np.testing.assert_allclose(pose6_from_T(T), poses, atol=1e-12)
    np.testing.assert_allclose(T_from_pose6(poses[7]), T[7], atol=0)
    np.testing.assert_allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.broadcast_to(np.eye(3), (50, 3, 3)),
                               atol=1e-12)
    np.testing.assert_allclose(rt6_from_T(T_from_rt6(poses)), poses, atol=1e-12)


def test_pose6_is_translation_then_rotation_and_rt6_the_reverse():
    """A quarter turn about z and a shift (1, 2, 3): pose6 (t, r) and OpenCV's (rvec, tvec) give one matrix."""
    expected = np.eye(4)
    expected[:3, :3], expected[:3, 3] = QUARTER_TURN_Z, [1, 2, 3]
    pose6 = np.array([1, 2, 3, 0, 0, np.pi / 2])
    rt6 = np.array([0, 0, np.pi / 2, 1, 2, 3])
    np.testing.assert_allclose(T_from_pose6(pose6), expected, atol=1e-15)
    np.testing.assert_allclose(T_from_rt6(rt6), expected, atol=1e-15)
    np.testing.assert_allclose(T_from_rvec_tvec(rt6[:3], rt6[3:]), expected, atol=1e-15)
    assert not np.allclose(T_from_pose6(rt6), expected)  # the orders differ: read one as the other and it is wrong
    rvec, tvec = rvec_tvec_from_T(expected)
    np.testing.assert_allclose(np.concatenate([rvec, tvec]), rt6, atol=1e-15)
    np.testing.assert_allclose(transform_points(expected, np.array([[1.0, 0, 0]])), [[1, 3, 3]], atol=1e-15)


def test_axis_angle_agrees_with_opencv():
    rng = np.random.default_rng(1)
    rvecs = _random_pose6(rng, 20)[:, 3:]
    R = R_from_axis_angle(rvecs.reshape(4, 5, 3))
    assert R.shape == (4, 5, 3, 3)
    for r, M in zip(rvecs, R.reshape(-1, 3, 3)):
        np.testing.assert_allclose(M, cv2.Rodrigues(r)[0], atol=1e-14)
    np.testing.assert_allclose(axis_angle_from_R(R).reshape(-1, 3), rvecs, atol=1e-12)
    np.testing.assert_allclose(axis_angle_from_R(np.eye(3)), np.zeros(3), atol=0)


def test_composition_maps_points_through_each_frame():
    """T_a_c = T_a_b @ T_b_c; T_b_a = inv(T_a_b)."""
    rng = np.random.default_rng(2)
    T_a_b, T_b_c = T_from_pose6(_random_pose6(rng, 2))
    points_c = rng.normal(size=(10, 3))
    points_b = transform_points(T_b_c, points_c)
    np.testing.assert_allclose(transform_points(T_a_b @ T_b_c, points_c), transform_points(T_a_b, points_b), atol=1e-12)
    np.testing.assert_allclose(transform_points(np.linalg.inv(T_a_b), transform_points(T_a_b, points_b)), points_b,
                               atol=1e-12)


def test_camera_frame_and_pixel_centres():
    """T_cam_world takes world points into the OpenCV camera frame (z forward, x right, y down); the principal
    point (cx, cy) is a pixel centre, at integer coordinates."""
    from calibration.camera import Camera

    T_cam_world = T_from_pose6(np.array([0.1, -0.2, 1.5, 0.05, 0.3, -0.1]))
    cam = Camera("c", 640, 480, np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]]), np.zeros(4),
                 T_cam_world[:3, :3], T_cam_world[:3, 3])
    np.testing.assert_allclose(cam.T_cam_world, T_cam_world, atol=1e-15)
    on_axis = transform_points(np.linalg.inv(T_cam_world), np.array([[0, 0, 2.0], [0.1, 0, 2.0], [0, 0.1, 2.0]]))
    centre, right, down = cam.project(on_axis)
    np.testing.assert_allclose(centre, [320, 240], atol=1e-9)
    np.testing.assert_allclose(right, [360, 240], atol=1e-9)
    np.testing.assert_allclose(down, [320, 280], atol=1e-9)
    rvec, tvec = rvec_tvec_from_T(T_cam_world)
    np.testing.assert_allclose(cv2.projectPoints(on_axis, rvec, tvec, cam.K, cam.dist)[0].reshape(-1, 2),
                               [centre, right, down], atol=1e-9)


def test_synthetic_head_pose_is_a_pose6_of_the_face_frame(tiny):
    """The ground truth's per-frame `pose`, read with T_from_pose6, takes the face rig's landmarks (the rig/
    folder the studio wrote) onto landmarks3d, and the cameras' T_cam_world onto landmarks2d."""
    from stages.capture.face_rig import load_face_rig
    from stages.capture.session import Session
    from stages.ground_truth import ground_truth

    art = tiny.artifact("capture")
    gt = ground_truth(art)
    face_rig = load_face_rig(art / "rig")
    session = Session.load(art)
    take = next(iter(session.takes))
    truth = gt.take(take)
    controls = gt.labels(take)["controls"]
    for f in (0, session.takes[take] // 2, session.takes[take] - 1):
        T_world_face = T_from_pose6(truth["pose"][f])
        face = face_rig.deformed(dict(zip(controls, truth["weights"][f])))[face_rig.landmarks]
        world = transform_points(T_world_face, face)
        np.testing.assert_allclose(world, truth["landmarks3d"][f], atol=5e-6)  # the OBJ files keep 0.1 um
        assert not np.allclose(transform_points(T_from_rt6(truth["pose"][f]), face), world, atol=1e-4)
        for ci, cam_id in enumerate(session.cameras):
            cam = gt.cameras[cam_id]
            in_camera = transform_points(cam.T_cam_world, truth["landmarks3d"][f])
            assert (in_camera[:, 2] > 0.5).all()  # z forward: the face is in front of every camera
            np.testing.assert_allclose(cam.project(truth["landmarks3d"][f]), truth["landmarks2d"][f, ci], atol=1e-9)


def test_axis_angle_agrees_with_scipy_near_no_turn_and_a_half_turn():
    """The numpy conversions against scipy's Rotation, where the formulas need their series (angles down to 1e-12
    rad) and the quaternion's other branches (angles up to and at pi, where r and -r are the same rotation)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    axis = rng.normal(size=(3000, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([10 ** rng.uniform(-12, -2, 1000), rng.uniform(0, np.pi, 1000),
                            np.pi - 10 ** rng.uniform(-12, -2, 990), np.full(10, np.pi)])
    r = axis * angle[:, None]
    R = Rotation.from_rotvec(r).as_matrix()
    np.testing.assert_allclose(R_from_axis_angle(r), R, atol=1e-14)
    back = axis_angle_from_R(R)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), angle, atol=1e-12)
    same = np.minimum(np.abs(back - r).max(axis=1), np.abs(back + r).max(axis=1))  # -r only at pi
    assert same.max() < 1e-12
    np.testing.assert_allclose(back[:-10], Rotation.from_matrix(R[:-10]).as_rotvec(), atol=1e-12)
