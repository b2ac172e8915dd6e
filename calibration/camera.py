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
        # into the camera frame first: projectPoints with a zero pose needs no rvec (a Rodrigues conversion per call)
        cam = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ self.R.T + self.t
        px, J = cv2.projectPoints(cam.reshape(-1, 1, 3), ZERO3, ZERO3, self.K, self.dist)
        if not jacobian:
            return px.reshape(-1, 2)
        # with a zero pose, the derivative with respect to projectPoints' translation is that with respect to the
        # camera-frame point: exact, from the same call
        return px.reshape(-1, 2), J[:, 3:6].reshape(len(cam), 2, 3) @ self.R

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
