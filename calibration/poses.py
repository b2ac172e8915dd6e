"""Rigid transforms and the 6-vectors that encode them: the one module that converts (docs/conventions.md).

- `T_a_b`: a 4x4 matrix mapping points in frame b into frame a; `T_a_c = T_a_b @ T_b_c`.
- `pose6 = (t, r)`: the project's 6-vector, translation (3, metres) then axis-angle rotation (3, radians),
  of the transform p -> R(r) p + t (the synthetic head pose is one, model to world).
- OpenCV's `(rvec, tvec)` (rotation first, as cv2.solvePnP returns it) keeps its names; `rt6` is their
  concatenation r then t, the order of calibration's parameter vectors and of mrcal's `rt`.

Every function accepts one vector / matrix or a stack of them (leading dimensions), and returns the same.
"""

from __future__ import annotations

import numpy as np


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): skew(a) @ b = a x b."""
    K = np.zeros((*v.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def R_from_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of axis-angle vectors (..., 3): axis times angle in radians (Rodrigues:
    R = I + sin(a)/a K + (1 - cos(a))/a^2 K^2, K = skew(r), with their series below 1e-4 rad)."""
    r = np.asarray(r, dtype=np.float64)
    a2 = (r * r).sum(axis=-1)
    a = np.sqrt(a2)
    small = a < 1e-4
    safe = np.where(small, 1.0, a)
    sinc = np.where(small, 1 - a2 / 6 + a2 * a2 / 120, np.sin(safe) / safe)
    cosc = np.where(small, 0.5 - a2 / 24 + a2 * a2 / 720, (1 - np.cos(safe)) / (safe * safe))
    K = _skew(r)
    return np.eye(3) + sinc[..., None, None] * K + cosc[..., None, None] * (K @ K)


def axis_angle_from_R(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3), angle in [0, pi], of rotation matrices (..., 3, 3) (orthonormal to rounding).
    Through the unit quaternion, computed from the largest of its four components (Shepperd's method, stable at
    every angle, pi included), then angle 2 atan2(|v|, w) with its series near 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    d = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    trace = d.sum(axis=1)
    pick = np.argmax(np.concatenate([d, trace[:, None]], axis=1), axis=1)  # 0-2: x, y or z largest; 3: w
    q = np.empty((len(m), 4))  # x, y, z, w
    for k in range(3):  # the branches of the four candidates, each over all its matrices at once
        i, j, n = k, (k + 1) % 3, (k + 2) % 3
        rows = pick == k
        mm = m[rows]
        q[rows, i] = 1 - trace[rows] + 2 * mm[:, i, i]
        q[rows, j] = mm[:, j, i] + mm[:, i, j]
        q[rows, n] = mm[:, n, i] + mm[:, i, n]
        q[rows, 3] = mm[:, n, j] - mm[:, j, n]
    rows = pick == 3
    mm = m[rows]
    q[rows, 0] = mm[:, 2, 1] - mm[:, 1, 2]
    q[rows, 1] = mm[:, 0, 2] - mm[:, 2, 0]
    q[rows, 2] = mm[:, 1, 0] - mm[:, 0, 1]
    q[rows, 3] = 1 + trace[rows]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3] < 0, -1.0, 1.0)[:, None]
    v = np.linalg.norm(q[:, :3], axis=1)
    angle = 2 * np.arctan2(v, q[:, 3])
    small = angle < 1e-3
    a2 = angle * angle
    scale = np.where(small, 2 + a2 / 12 + 7 * a2 * a2 / 2880, angle / np.where(small, 1.0, v))
    return (q[:, :3] * scale[:, None]).reshape(*R.shape[:-2], 3)


def T_from_R_t(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transforms (..., 4, 4) of rotations (..., 3, 3) and translations (..., 3): p -> R p + t."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def T_from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """4x4 transforms of OpenCV's (rvec, tvec): p -> R(rvec) p + tvec."""
    return T_from_R_t(R_from_axis_angle(rvec), tvec)


def rvec_tvec_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's (rvec, tvec) of 4x4 transforms."""
    T = np.asarray(T, dtype=np.float64)
    return axis_angle_from_R(T[..., :3, :3]), T[..., :3, 3].copy()


def T_from_rt6(rt6: np.ndarray) -> np.ndarray:
    """4x4 transforms of rt6 vectors (..., 6): rvec then tvec."""
    rt6 = np.asarray(rt6, dtype=np.float64)
    return T_from_rvec_tvec(rt6[..., :3], rt6[..., 3:])


def rt6_from_T(T: np.ndarray) -> np.ndarray:
    """rt6 vectors (..., 6), rvec then tvec, of 4x4 transforms."""
    return np.concatenate(rvec_tvec_from_T(T), axis=-1)


def T_from_pose6(pose6: np.ndarray) -> np.ndarray:
    """4x4 transforms of the project's pose6 vectors (..., 6): translation then axis-angle rotation."""
    pose6 = np.asarray(pose6, dtype=np.float64)
    return T_from_R_t(R_from_axis_angle(pose6[..., 3:]), pose6[..., :3])


def pose6_from_T(T: np.ndarray) -> np.ndarray:
    """The project's pose6 vectors (..., 6), translation then axis-angle rotation, of 4x4 transforms."""
    rvec, tvec = rvec_tvec_from_T(T)
    return np.concatenate([tvec, rvec], axis=-1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) in frame b mapped by T_a_b (4, 4) into frame a."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
