"""The one function that poses the face model: x = T(x0 + B b), shared by track, texture, preview and exports.

T is the model-to-world pose as a pose6 (translation, then axis-angle; docs/conventions.md), b the PCA
weights. The Jacobian is with respect to a local perturbation of the pose (the rotation updated on
the left, R <- exp([d_r]x) R, the translation t <- t + d_t) and to b: the form a Gauss-Newton step
takes, free of the axis-angle chart's singularity at pi.
"""

from __future__ import annotations

import numpy as np

from calibration.poses import R_from_axis_angle


def deformed(x0: np.ndarray, basis: np.ndarray, b: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """x0 + B b in the model frame, (N, 3), or only at `vertices`."""
    if vertices is not None:
        x0, basis = x0[vertices], basis[:, vertices]
    return x0 + np.tensordot(b, basis, axes=1)


def posed_mesh(x0: np.ndarray, basis: np.ndarray, pose6: np.ndarray, b: np.ndarray, vertices: np.ndarray | None = None,
               jacobian: bool = False):
    """World vertices (N, 3) of the model posed by pose6 with weights b (only `vertices` where given).

    With jacobian, also d(vertices)/d(d_r, d_t, b): (N, 3, 6 + K), d_r and d_t the local perturbation
    of the pose described in the module docstring."""
    R = R_from_axis_angle(np.asarray(pose6[3:6], dtype=np.float64))
    local = deformed(x0, basis, b, vertices)
    rotated = local @ R.T
    world = rotated + np.asarray(pose6[:3], dtype=np.float64)
    if not jacobian:
        return world
    B = basis if vertices is None else basis[:, vertices]  # (K, N, 3)
    J = np.zeros((len(world), 3, 6 + len(b)))
    x, y, z = rotated[:, 0], rotated[:, 1], rotated[:, 2]
    # d(exp([d]x) p)/dd at d = 0 is -[p]x
    J[:, 0, 1], J[:, 0, 2] = z, -y
    J[:, 1, 0], J[:, 1, 2] = -z, x
    J[:, 2, 0], J[:, 2, 1] = y, -x
    J[:, :, 3:6] = np.eye(3)
    J[:, :, 6:] = np.einsum("ij,knj->nik", R, B)
    return world, J


def perturbed(pose6: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The pose6 after the local step (d_r, d_t) = delta[:6]: R <- exp([d_r]x) R, t <- t + d_t."""
    from calibration.poses import axis_angle_from_R

    R = R_from_axis_angle(delta[:3]) @ R_from_axis_angle(pose6[3:6])
    return np.concatenate([pose6[:3] + delta[3:6], axis_angle_from_R(R)])
