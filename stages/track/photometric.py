"""E_img of the paper's Eq. 4 as multi-view photometric consistency (the choice and its figures: docs/stages/track.md).

For sample vertices v seen by camera c (stages/visibility.py: facing, not grazing, not occluded), the
residual is r_cv = I_c(pi_c(x_v)) / g_c - a_v: the camera's grey level at the vertex's projection,
divided by the camera's gain g_c, against the vertex's appearance a_v, the gain-corrected mean over the
cameras that see it. a and g are solved in closed form at the current geometry, then the pose and the
weights by Levenberg-Marquardt with a and g held (an alternation that lowers the same cost at each
step). Diffuse shading is the same in every camera, so it cancels: the geometry is right where the
cameras agree. The images are blurred (coarse to fine) so that the term sees errors of a few pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.camera import Camera
from stages.imaging import fit_gains, sample_bilinear
from stages.mesh_geometry import geometric_vertices, vertex_normals
from stages.visibility import camera_view


def image_planes(gray: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) float32: the grey image in [0, 1] blurred by sigma (px), and its x and y derivatives. They are
    sampled in float64 (`_grey`), so that samples and their differences keep the precision the Jacobian's checks
    and the solver's steps need."""
    image = gray.astype(np.float32) / 255.0
    if sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    dx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    dy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
    return cv2.merge([image, dx, dy])


def sample_vertices(basis: np.ndarray, spread: np.ndarray, count: int, fraction: float = 0.1,
                    weld: np.ndarray | None = None) -> np.ndarray:
    """Vertex ids whose deformation (each component at one standard deviation) reaches `fraction` of the
    largest: the surface the weights move, where E_img decides them; at most `count`, evenly drawn. With `weld`
    (a mesh split at UV seams) only geometric vertices, where normals on the welded faces are summed."""
    motion = np.sqrt(np.einsum("k,knj->n", spread**2, basis**2))
    keep = motion >= fraction * motion.max()
    if weld is not None:
        keep &= geometric_vertices(weld)
    ids = np.flatnonzero(keep)
    if len(ids) > count:
        ids = ids[np.linspace(0, len(ids) - 1, count).round().astype(np.int64)]
    return ids


@dataclass
class PhotometricTerm:
    """The image term of one frame: its cameras' grey images, the sample vertices, the term's weight."""

    cameras: list[Camera]
    gray: list[np.ndarray | None]  # per camera (H, W) uint8; None where the frame is missing
    samples: np.ndarray  # (P,) vertex ids
    weight: float  # cost of one observation at residual `sigma` (px^2, the landmark term's unit)
    sigma: float  # grey-level noise scale of a residual (0-1 units)
    huber: float  # Huber scale of the residual in units of sigma
    min_cos: float = 0.3
    planes: list[np.ndarray | None] = field(default_factory=list)  # per camera, over its `regions` box
    seen_boxes: list[tuple[int, int, int, int] | None] = field(default_factory=list)  # x0, y0, x1, y1 of the samples seen
    regions: list[tuple[int, int, int, int] | None] = field(default_factory=list)  # x0, y0, x1, y1 of the planes
    visible: np.ndarray | None = None  # (C, P) weights in [0, 1]
    gain: np.ndarray | None = None  # (C,)
    appearance: np.ndarray | None = None  # (P,)

    def set_blur(self, blur_px: float) -> None:
        """The image planes at this blur, over each camera's region of the samples it sees (a face is a quarter
        of a frame), with a margin for the blur kernel's reach (4 sigma), Sobel's and bilinear's pixel, and moves
        of the geometry in the solve of up to 8 px: inside it the planes are those of the whole image. Before
        `set_visibility`, over the whole images."""
        margin = int(np.ceil(4 * blur_px)) + 10
        boxes = self.seen_boxes or [None if g is None else (0, 0, g.shape[1], g.shape[0]) for g in self.gray]
        self.planes, self.regions = [], []
        for g, box in zip(self.gray, boxes):
            if g is None or box is None:
                self.planes.append(None)
                self.regions.append(None)
                continue
            x0, y0 = max(box[0] - margin, 0), max(box[1] - margin, 0)
            x1, y1 = min(box[2] + margin, g.shape[1]), min(box[3] + margin, g.shape[0])
            self.planes.append(image_planes(g[y0:y1, x0:x1], blur_px))
            self.regions.append((x0, y0, x1, y1))

    def set_visibility(self, world: np.ndarray, faces: np.ndarray) -> None:
        """Which camera sees which sample on the posed mesh world (N, 3) with faces on its geometric vertices
        (FaceModel.welded_faces: no crease in the normals at a UV seam); a sample counts where two or more do."""
        normals = vertex_normals(world, faces)[self.samples]
        points = world[self.samples]
        w = np.zeros((len(self.cameras), len(self.samples)))
        samples_px = np.zeros((len(self.cameras), len(self.samples), 2))
        for c, cam in enumerate(self.cameras):
            if self.gray[c] is None:
                continue
            px = cam.project(world)
            samples_px[c] = px[self.samples]
            view = camera_view(cam, world, faces, points, normals, min_cos=self.min_cos, vertex_px=px,
                               points_px=samples_px[c])
            w[c] = np.where(view.visible, view.cos, 0.0)  # foreshortened samples blur more: trust them less
        self.visible = w * ((w > 0).sum(axis=0) >= 2)
        self.seen_boxes = []
        for c in range(len(self.cameras)):
            seen = samples_px[c][self.visible[c] > 0]
            low, high = (np.floor(seen.min(0)), np.ceil(seen.max(0)) + 1) if len(seen) else (None, None)
            self.seen_boxes.append(None if low is None else (int(low[0]), int(low[1]), int(high[0]), int(high[1])))

    def _grey(self, world_samples: np.ndarray, jacobian: bool):
        values = np.zeros((len(self.cameras), len(self.samples), 3))
        J_px = np.zeros((len(self.cameras), len(self.samples), 2, 3)) if jacobian else None
        for c, cam in enumerate(self.cameras):
            if not (self.visible[c] > 0).any():
                continue
            if jacobian:
                px, J_px[c] = cam.project(world_samples, jacobian=True)
            else:
                px = cam.project(world_samples)
            values[c] = sample_bilinear(self.planes[c], px - self.regions[c][:2], np.float64)
        return values, J_px

    def set_reference(self, world_samples: np.ndarray, rounds: int = 3) -> None:
        """Gains and appearances that best explain the samples at this geometry (alternating closed forms)."""
        values, _ = self._grey(world_samples, False)
        gain, appearance = fit_gains(values[..., :1], self.visible, rounds, self.gain)
        self.gain, self.appearance = gain[:, 0], appearance[:, 0]

    def residuals(self, world_samples: np.ndarray, J_world: np.ndarray | None):
        """(r (C*P, 1), J (C*P, 1, D) or None, w (C*P,)): residuals in units of sigma, and each one's weight."""
        values, J_px = self._grey(world_samples, J_world is not None)
        r = (values[..., 0] / self.gain[:, None] - self.appearance[None]) / self.sigma
        w = self.weight * self.visible
        J = None
        if J_world is not None:
            grad = values[..., 1:] / (self.gain[:, None, None] * self.sigma)  # (C, P, 2)
            grad_world = (grad[:, :, None, :] @ J_px)[:, :, 0, :]  # (C, P, 3): d(residual)/d(world point)
            J = (grad_world[:, :, None, :] @ J_world[None])  # (C, P, 1, D)
            J = J.reshape(-1, 1, J.shape[-1])
        return r.reshape(-1, 1), J, w.ravel()
