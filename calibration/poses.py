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


def R_from_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of axis-angle vectors (..., 3): axis times angle in radians."""
    from scipy.spatial.transform import Rotation  # here, not at load: scipy.spatial is half a second of every CLI call

    r = np.asarray(r, dtype=np.float64)
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(*r.shape[:-1], 3, 3)


def axis_angle_from_R(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3), angle in [0, pi], of rotation matrices (..., 3, 3)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*R.shape[:-2], 3)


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
