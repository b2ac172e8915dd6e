"""E_img of the paper's Eq. 4: multi-view photometric consistency, by default summed with each camera against
itself at a neutral frame (the choice and its figures: docs/stages/track.md).

For sample vertices v seen by camera c (stages/visibility.py: facing, not grazing, not occluded), the
residual is r_cv = I_c(pi_c(x_v)) / g_c - a_v: the camera's grey level at the vertex's projection,
divided by the camera's gain g_c, against the vertex's appearance a_v, the gain-corrected mean over the
cameras that see it. a and g are solved in closed form at the current geometry, then the pose and the
weights by Levenberg-Marquardt with a and g held (an alternation that lowers the same cost at each
step). Diffuse shading is the same in every camera, so it cancels: the geometry is right where the
cameras agree. The images are blurred (coarse to fine) so that the term sees errors of a few pixels.

Against a neutral frame (`NeutralReference`, the paper's form): a_v becomes each camera's own grey level of the
sample at that frame, times the change of diffuse shading as its normal turned (`shading_ratio`), so that a point
sliding along the surface shows too. Both at once (`SummedTerms`, the stage's default): the two terms summed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from calibration.camera import Camera
from stages.imaging import fit_gains, sample_bilinear
from stages.mesh_geometry import geometric_vertices, vertex_normals
from stages.visibility import camera_view

if TYPE_CHECKING:
    from stages.facemodel.model import FaceModel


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


def border_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n_vertices,) bool: the vertices on the mesh's open border, an edge that only one face uses (take faces on
    geometric vertices, `weld[faces]`, so that a UV seam is not a border). Here and not in stages/mesh_geometry.py,
    which capture and facemodel import: docs/decisions.md, session 22."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    out = np.zeros(n_vertices, bool)
    out[unique[count == 1].ravel()] = True
    return out


def sample_vertices(basis: np.ndarray, spread: np.ndarray, count: int, fraction: float = 0.1,
                    weld: np.ndarray | None = None, faces: np.ndarray | None = None) -> np.ndarray:
    """Vertex ids whose deformation (each component at one standard deviation) reaches `fraction` of the
    largest: the surface the weights move, where E_img decides them; at most `count`, evenly drawn. With `weld`
    (a mesh split at UV seams) only geometric vertices, where normals on the welded faces are summed. With
    `faces` (on geometric vertices) none on the mesh's open border: such a vertex (the lips' inner rim) has no
    surface on one side, so its pixel blends in whatever lies behind it, differently in every camera
    (docs/stages/track.md, "Samples on the mesh's border")."""
    motion = np.sqrt(np.einsum("k,knj->n", spread**2, basis**2))
    keep = motion >= fraction * motion.max()
    if weld is not None:
        keep &= geometric_vertices(weld)
    if faces is not None:
        keep &= ~border_vertices(faces, len(keep))
    ids = np.flatnonzero(keep)
    if len(ids) > count:
        ids = ids[np.linspace(0, len(ids) - 1, count).round().astype(np.int64)]
    return ids


def model_samples(model: FaceModel, count: int) -> np.ndarray:
    """E_img's sample vertices on a face model: `sample_vertices` over its geometric vertices, none on its border."""
    return sample_vertices(model.basis, model.spread, count, weld=model.weld, faces=model.welded_faces)


def shading_ratio(values: np.ndarray, reference: np.ndarray, weights: np.ndarray, normals0: np.ndarray,
                  normals: np.ndarray, rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per camera gains g (C,) and per sample shading ratios s (P,) with values (C, P) ~ g x reference x s, where
    s = 1 + (n - n0) . M is the first-order change of a Lambertian shading (the lights fixed in the world, their
    direction and strength M unknown) as the normals turn from normals0 to normals (P, 3): the head's rotation
    and its deformation shade every camera's view alike. M and the gains are solved in closed form, alternating;
    samples with weight 0 do not count. The ratio's exact form (1 + n . L) / (1 + n0 . L) has a degenerate
    least-squares solution, where 1 + n0 . L vanishes, that explains any residual; this one only scales the turns
    of the normals (a component of M along which no normal turned, such as a rigid turn's axis, is held at 0 by a
    slight ridge, and changes no ratio)."""
    w = np.where(weights > 0, weights, 0.0)
    x = np.where(w > 0, values, 0.0)
    used = (w > 0).any(axis=1)
    turn = normals - normals0  # (P, 3)
    A = (reference[..., None] * turn[None]).reshape(-1, 3)  # x / g - reference = reference (n - n0) . M
    AtW = A.T * w.ravel()
    gram = AtW @ A
    gram += 1e-6 * max(np.trace(gram), 1e-12) * np.eye(3)

    def gains(shading: np.ndarray) -> np.ndarray:  # minimise sum w (x / g - reference s)^2 over 1 / g, per camera
        inverse = (w * x * reference * shading[None]).sum(1) / np.maximum((w * x**2).sum(1), 1e-12)
        return np.where(used, 1.0 / np.maximum(inverse, 1e-6), 1.0)

    shading = np.ones(len(turn))
    for _ in range(rounds):
        gain = gains(shading)
        shading = 1 + turn @ np.linalg.solve(gram, AtW @ (x / gain[:, None] - reference).ravel())
    return gains(shading), shading


@dataclass
class NeutralReference:
    """A neutral frame's appearance of the samples in each camera: the paper's reference from the neutral
    registration, kept per camera so that each camera's specular highlights and colour gain cancel."""

    values: dict[float, np.ndarray]  # blur (px) -> (C, P) grey levels
    seen: np.ndarray  # (C, P) visibility weights at the neutral frame
    normals: np.ndarray  # (P, 3) the samples' normals at the neutral frame (world)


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
    target: np.ndarray | None = None  # (C, P) or (1, P): what each camera's sample should read, divided by its gain
    # the neutral frame's grey levels per camera (C, P) at each blur, where its cameras saw the samples: set, each
    # camera is compared with itself at that frame instead of with the other cameras (`NeutralReference`)
    neutral: NeutralReference | None = None
    faces: np.ndarray | None = None  # (F, 3) of the last `set_visibility`: the normals of the shading ratio
    blur_px: float | None = None
    # the last `_grey`: its planes, cameras, sample points and result, for the next call at the same points (a
    # solve's first evaluation samples where the references were just set, the last one where the next solve starts)
    _last_grey: tuple | None = field(default=None, init=False, repr=False)

    def set_weight(self, weight: float) -> None:
        """The cost of one observation at a residual of sigma from now on."""
        self.weight = weight

    def set_huber(self, huber: float) -> None:
        """The Huber scale of the residuals, in units of sigma, from now on."""
        self.huber = huber

    def set_blur(self, blur_px: float, boxes: list[tuple[int, int, int, int] | None] | None = None) -> None:
        """The image planes at this blur, over each camera's region of the samples it sees (a face is a quarter
        of a frame), with a margin for the blur kernel's reach (4 sigma), Sobel's and bilinear's pixel, and moves
        of the geometry in the solve of up to 8 px: inside it the planes are those of the whole image. Before
        `set_visibility`, over the whole images. boxes: per camera x0, y0, x1, y1 to cover instead (SummedTerms:
        the union of its terms')."""
        self.blur_px = blur_px
        margin = int(np.ceil(4 * blur_px)) + 10
        if boxes is None:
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

    def camera_views(self, world: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each camera's view of the samples on the posed mesh world (N, 3): weights (C, P), the cosine of the
        viewing angle where the camera sees the sample (0 elsewhere), and pixels (C, P, 2)."""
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
        return w, samples_px

    def set_visibility(self, world: np.ndarray, faces: np.ndarray,
                       views: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Which camera sees which sample on the posed mesh world (N, 3) with faces on its geometric vertices
        (FaceModel.welded_faces: no crease in the normals at a UV seam); a sample counts where two or more do, or,
        against a neutral frame, in each camera that sees it now and saw it there. views: `camera_views` of the
        same mesh, where another term over these samples and cameras has them."""
        self.faces = faces
        w, samples_px = views if views is not None else self.camera_views(world, faces)
        if self.neutral is None:
            self.visible = w * ((w > 0).sum(axis=0) >= 2)
        else:
            self.visible = w * (self.neutral.seen > 0)
        self.seen_boxes = []
        for c in range(len(self.cameras)):
            seen = samples_px[c][self.visible[c] > 0]
            low, high = (np.floor(seen.min(0)), np.ceil(seen.max(0)) + 1) if len(seen) else (None, None)
            self.seen_boxes.append(None if low is None else (int(low[0]), int(low[1]), int(high[0]), int(high[1])))

    def _grey(self, world_samples: np.ndarray, jacobian: bool, cameras: np.ndarray | None = None):
        """The planes (grey level, x and y derivatives) at the samples' projections (C, P, 3), and with `jacobian`
        the projections' Jacobians (C, P, 2, 3); zero in the cameras left out: those that see no sample, or those
        not in `cameras` (C,) bool where given."""
        cameras = (self.visible > 0).any(axis=1) if cameras is None else cameras
        last = self._last_grey
        if (last is not None and last[0] is self.planes and np.array_equal(last[1], cameras)
                and last[2].shape == world_samples.shape and np.abs(last[2] - world_samples).max() <= 1e-12
                and (last[3][1] is not None or not jacobian)):  # the same points to a picometre
            return last[3]
        values = np.zeros((len(self.cameras), len(self.samples), 3))
        J_px = np.zeros((len(self.cameras), len(self.samples), 2, 3)) if jacobian else None
        for c, cam in enumerate(self.cameras):
            if not cameras[c]:
                continue
            if jacobian:
                px, J_px[c] = cam.project(world_samples, jacobian=True)
            else:
                px = cam.project(world_samples)
            values[c] = sample_bilinear(self.planes[c], px - self.regions[c][:2], np.float64)
        result = (values, J_px)
        self._last_grey = (self.planes, cameras.copy(), world_samples.copy(), result)
        return result

    def set_reference(self, world: np.ndarray, rounds: int = 3, values: np.ndarray | None = None) -> None:
        """Gains and appearances that best explain the samples on the posed mesh world (N, 3) (alternating closed
        forms). Against a neutral frame, the appearances are its grey levels in each camera, times the change of
        diffuse shading its normals have undergone (`shading_ratio`), and the gains and the light are solved.
        values: `_grey` of the samples there, where another term over the same planes has sampled them."""
        # with the projections' Jacobians: the solve that follows starts here and takes them from `_grey`'s memo
        values = self._grey(world[self.samples], True)[0] if values is None else values
        if self.neutral is None:
            gain, appearance = fit_gains(values[..., :1], self.visible, rounds, self.gain)
            self.gain, self.target = gain[:, 0], appearance[:, 0][None]
            return
        normals = vertex_normals(world, self.faces)[self.samples]
        reference = self.neutral.values[self.blur_px]
        self.gain, shading = shading_ratio(values[..., 0], reference, self.visible, self.neutral.normals, normals, rounds)
        self.target = reference * shading[None]

    def neutral_reference(self, world: np.ndarray, blurs_px: tuple[float, ...]) -> NeutralReference:
        """This frame, on the posed mesh world (N, 3) after `set_visibility`, as the neutral reference of others:
        each camera's grey levels of the samples it sees at every blur, and the samples' normals."""
        values = {}
        for blur in blurs_px:
            self.set_blur(blur)
            values[blur] = np.nan_to_num(self._grey(world[self.samples], False)[0][..., 0])  # NaN: not projected
        return NeutralReference(values, self.visible, vertex_normals(world, self.faces)[self.samples])

    def residuals(self, world_samples: np.ndarray, jacobian: bool, grey: tuple[np.ndarray, np.ndarray | None] | None = None
                  ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """(r (C, P), G (C, P, 3) or None, w (C, P)): residuals in units of sigma, each one's derivative with respect
        to its sample's world point (the Jacobian with respect to the params is G times the sample's posed_mesh
        Jacobian: solve._sample_normal_equations forms the normal equations in that order, without the C-fold
        product), and each one's weight. grey: `_grey` of these samples where another term over the same planes has
        sampled them."""
        values, J_px = grey if grey is not None else self._grey(world_samples, jacobian)
        r = (values[..., 0] / self.gain[:, None] - self.target) / self.sigma
        G = None
        if jacobian:
            grad = values[..., 1:] / (self.gain[:, None, None] * self.sigma)  # (C, P, 2)
            G = (grad[:, :, None, :] @ J_px)[:, :, 0, :]  # (C, P, 3): d(residual)/d(world point)
        return r, G, self.weight * self.visible


def _union_box(boxes: tuple[tuple[int, int, int, int] | None, ...]) -> tuple[int, int, int, int] | None:
    """The smallest x0, y0, x1, y1 box that holds the given ones (None: no box)."""
    found = np.array([box for box in boxes if box is not None]).reshape(-1, 4)
    if not len(found):
        return None
    return (*(int(v) for v in found[:, :2].min(axis=0)), *(int(v) for v in found[:, 2:].max(axis=0)))


class SummedTerms:
    """Several image terms over the same samples and cameras, summed (`image_reference: both`: the cameras against
    each other and each against itself at the neutral frame), with PhotometricTerm's interface to the solver."""

    def __init__(self, terms: list[PhotometricTerm]):
        self.terms = terms
        self.samples = terms[0].samples
        self.huber = terms[0].huber

    def set_visibility(self, world: np.ndarray, faces: np.ndarray) -> None:
        views = self.terms[0].camera_views(world, faces)  # one depth test per camera for all the terms
        for term in self.terms:
            term.set_visibility(world, faces, views)

    def set_weight(self, weight: float) -> None:
        """Every term's cost of one observation at a residual of sigma from now on."""
        for term in self.terms:
            term.set_weight(weight)

    def set_huber(self, huber: float) -> None:
        """The Huber scale of every term's residuals (the solver reads `huber`), in units of sigma, from now on."""
        self.huber = huber
        for term in self.terms:
            term.set_huber(huber)

    def set_blur(self, blur_px: float) -> None:
        """One set of planes for all the terms, over the union of the regions their samples take (inside each
        term's own region and margin, the planes of the whole image as before)."""
        boxes = None  # before set_visibility: the whole images
        if all(term.seen_boxes for term in self.terms):
            boxes = [_union_box(per_camera) for per_camera in zip(*[term.seen_boxes for term in self.terms])]
        first = self.terms[0]
        first.set_blur(blur_px, boxes)
        for term in self.terms[1:]:
            term.planes, term.regions, term.blur_px = first.planes, first.regions, blur_px

    def set_reference(self, world: np.ndarray) -> None:
        values, _ = self.terms[0]._grey(world[self.samples], True, self._cameras())  # as PhotometricTerm's
        for term in self.terms:
            term.set_reference(world, values=values)

    def _cameras(self) -> np.ndarray:
        """(C,) bool: the cameras in which one of the terms sees a sample."""
        return np.any([(term.visible > 0).any(axis=1) for term in self.terms], axis=0)

    def residuals(self, world_samples: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Each term's residuals, derivatives and weights stacked camera-wise, (terms * C, P) and (terms * C, P, 3)
        (PhotometricTerm.residuals), from one sampling of the planes in every camera that one of them uses."""
        grey = self.terms[0]._grey(world_samples, jacobian, self._cameras())
        parts = [term.residuals(world_samples, jacobian, grey) for term in self.terms]
        G = np.concatenate([part[1] for part in parts]) if jacobian else None
        return np.concatenate([part[0] for part in parts]), G, np.concatenate([part[2] for part in parts])
