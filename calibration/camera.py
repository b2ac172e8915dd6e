"""Camera models: pinhole + OpenCV distortion (4, 5, 8, 12 or 14 coefficients). The one place where
projection, unprojection, undistortion and their Jacobians live.

Conventions (docs/conventions.md): OpenCV cameras (x right, y down, z forward), world-to-camera R, t
(`T_cam_world`), metres, pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .poses import T_from_R_t, axis_angle_from_R

# OpenCV's distortion vectors by length: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]
ZERO3 = np.zeros(3)
# from this many points Camera.project computes the lens model in numpy (project_camera_frame): projectPoints works
# out its Jacobians with respect to every parameter on every call, 4 times numpy's time on a face mesh's 14,624
# vertices, while under a few hundred points its one call beats numpy's fixed cost (0.02 against 0.09 ms at 68)
NUMPY_FROM_POINTS = 256
MODELS = {4: "opencv4", 5: "opencv5", 8: "opencv8", 12: "opencv12", 14: "opencv14"}


@dataclass
class Camera:
    id: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    rms_px: float | None = None

    @property
    def model(self) -> str:
        return MODELS.get(len(self.dist), f"opencv{len(self.dist)}")

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def rvec(self) -> np.ndarray:
        """OpenCV's rvec of R (world to camera)."""
        return axis_angle_from_R(self.R)

    @property
    def T_cam_world(self) -> np.ndarray:
        """The 4x4 transform taking world points into this camera's frame."""
        return T_from_R_t(self.R, self.t)

    def to_json(self) -> dict:
        out = {"id": self.id, "width": self.width, "height": self.height, "model": self.model,
               "K": self.K.tolist(), "dist": self.dist.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
               "gain": self.gain.tolist()}
        if self.rms_px is not None:
            out["rms_px"] = self.rms_px
        return out

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        return cls(d["id"], int(d["width"]), int(d["height"]), np.array(d["K"], float), np.array(d["dist"], float),
                   np.array(d["R"], float), np.array(d["t"], float), np.array(d.get("gain", [1, 1, 1]), float),
                   d.get("rms_px"))

    def project(self, points: np.ndarray, jacobian: bool = False):
        """World points (N, 3) to distorted pixels (N, 2); with jacobian, also d(pixels)/d(points) (N, 2, 3)."""
        cam = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ self.R.T + self.t
        if len(self.dist) > 8 or len(cam) < NUMPY_FROM_POINTS:
            return self._project_opencv(cam, jacobian)
        px, J_cam = project_camera_frame(cam, self.K, self.dist, jacobian)
        # one (2N, 3) @ (3, 3) product: a stack of N small ones costs 8 times as much
        return px if not jacobian else (px, (J_cam.reshape(-1, 3) @ self.R).reshape(-1, 2, 3))

    def _project_opencv(self, cam: np.ndarray, jacobian: bool):
        """OpenCV's projectPoints of camera-frame points: the thin-prism and tilted models (12 and 14 coefficients),
        and a few points, where its one call costs less than numpy's many."""
        # with a zero pose projectPoints needs no rvec (a Rodrigues conversion per call), and its derivative with
        # respect to the translation is that with respect to the camera-frame point: exact, from the same call
        px, J = cv2.projectPoints(cam.reshape(-1, 1, 3), ZERO3, ZERO3, self.K, self.dist)
        if not jacobian:
            return px.reshape(-1, 2)
        return px.reshape(-1, 2), (J[:, 3:6] @ self.R).reshape(len(cam), 2, 3)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to unit viewing rays in the camera frame (N, 3)."""
        norm = self.undistort_points(pixels)
        rays = np.hstack([norm, np.ones((len(norm), 1))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def undistort_points(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to normalised image coordinates (N, 2) of the pinhole model."""
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        return cv2.undistortPoints(pixels.reshape(-1, 1, 2).astype(np.float64), self.K, self.dist, None, None, None,
                                   criteria).reshape(-1, 2)


def project_camera_frame(cam: np.ndarray, K: np.ndarray, dist: np.ndarray, jacobian: bool = False):
    """Camera-frame points (N, 3) to distorted pixels (N, 2) through OpenCV's lens model of up to 8 coefficients
    (k1 k2 p1 p2 [k3 [k4 k5 k6]]), computed as cv2.projectPoints computes it (fx, fy, cx, cy of K, no skew; 1 / z
    taken as 1 at z = 0); with jacobian, also d(pixels)/d(camera-frame point) (N, 2, 3), else None."""
    if len(dist) > 8:
        raise ValueError(f"the numpy lens model takes up to 8 coefficients, not {len(dist)}")
    k1, k2, p1, p2, k3, k4, k5, k6 = np.concatenate([np.asarray(dist, np.float64), np.zeros(8 - len(dist))])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = cam[:, 2]
    inv_z = 1.0 / np.where(z != 0, z, 1.0)
    x, y = cam[:, 0] * inv_z, cam[:, 1] * inv_z
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    xy = x * y
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    px = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
    if not jacobian:
        return px, None
    d_radial = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) * den - num * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / den**2
    J_d = np.empty((len(cam), 2, 2))  # d(pixels)/d(x, y)
    J_d[:, 0, 0] = fx * (radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x)
    J_d[:, 0, 1] = fx * (2 * xy * d_radial + 2 * p1 * x + 2 * p2 * y)
    J_d[:, 1, 0] = fy * (2 * xy * d_radial + 2 * p1 * x + 2 * p2 * y)
    J_d[:, 1, 1] = fy * (radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x)
    # times d(x, y)/d(camera-frame point) = [[1/z, 0, -x/z], [0, 1/z, -y/z]], written out (a stack of small products
    # costs more than the whole lens model)
    J = np.empty((len(cam), 2, 3))
    J[:, :, 0] = J_d[:, :, 0] * inv_z[:, None]
    J[:, :, 1] = J_d[:, :, 1] * inv_z[:, None]
    J[:, :, 2] = J_d[:, :, 0] * (-x * inv_z)[:, None] + J_d[:, :, 1] * (-y * inv_z)[:, None]
    return px, J
