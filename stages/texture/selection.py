"""The source camera of every triangle in every frame: the paper's Eq. 5, solved by alpha-expansion.

E(C) = sum_t,i D(f_i^t, c_i^t) + lambda sum_(i,j) V_ij(c_i^t, c_j^t) + eta sum_t,i [c_i^t != c_i^t-1]

- D (frame_terms): 1 - q_c / max_c' q_c', q the triangle's quality in camera c: its projected area in pixels
  (texrecon's `area`), or area times the mean gradient magnitude under it (`gmi`, texrecon's default). Infinite
  where the triangle faces away, is seen at a grazing angle, leaves the image, is occluded (the depth test of
  stages/visibility.py) or the camera is held out or has no image.
- V_ij: for triangles sharing an edge, the colour difference at the edge's midpoint sampled in both cameras
  (after per-camera gain), truncated at tau; zero for the same camera. A truncated distance is not a
  metric, so an expansion move may need a term made submodular: alpha_expansion truncates those and counts them.
- The temporal term: a Potts penalty eta when a triangle's camera changes from one frame to the next.

Bounded memory (solve_take): frames are solved in windows of W; a window starts with the last frame of the one
before, its labels fixed, so the temporal term crosses windows and memory is that of W + 1 frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from calibration.camera import Camera
from stages.imaging import sample_bilinear
from stages.mesh_geometry import face_normals, vertex_normals
from stages.visibility import camera_view

from .expansion import alpha_expansion


def adjacency(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of triangles sharing an edge (E, 2) and that edge's two vertices (E, 2); edges of three or more
    triangles (non-manifold) pair the first two."""
    corners = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(faces)), 3)
    key = np.sort(corners, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner = key[order], owner[order]
    same = (key[1:] == key[:-1]).all(axis=1)
    return np.stack([owner[:-1][same], owner[1:][same]], axis=1), key[:-1][same]


@dataclass
class VertexViews:
    """Which camera sees which vertex of a posed mesh, (C, N) bool (facing, not grazing, not occluded; a camera without
    an image sees none), and where, (C, N, 2) pixels: found with the data term's depth test, so that the frame's seam
    levelling needs no second one."""

    visible: np.ndarray
    px: np.ndarray

    def without(self, camera: int) -> VertexViews:
        """The same views with one camera seeing nothing (held out)."""
        visible = self.visible.copy()
        visible[camera] = False
        return VertexViews(visible, self.px)


@dataclass
class FrameTerms:
    """One frame's terms: the data cost (F, C) (inf: infeasible) and edge colours (E, C, 3) (gain-corrected)."""

    cost: np.ndarray
    edge_colour: np.ndarray
    area_px: np.ndarray  # (F, C) projected area where feasible, else 0
    vertices: VertexViews | None = None


def frame_terms(cameras: list[Camera], images: list[np.ndarray | None], gains: np.ndarray, world: np.ndarray,
                faces: np.ndarray, edge_vertices: np.ndarray, data_term: Literal["area", "gmi"], min_cos: float) -> FrameTerms:
    """The terms of one frame: world (N, 3) the posed mesh, images (H, W, 3) float32 per camera (None: missing),
    gains (C, 3)."""
    C, F, N = len(cameras), len(faces), len(world)
    scaled = face_normals(world, faces)  # length twice the area: the vertex normals' weights
    normals = scaled / np.maximum(np.linalg.norm(scaled, axis=1, keepdims=True), 1e-20)
    corners = [np.take(world, faces[:, k], axis=0) for k in range(3)]  # np.take: a fraction of fancy indexing's cost
    centroids = (corners[0] + corners[1] + corners[2]) / 3
    # the triangles' centroids and the vertices tested against one depth buffer per camera: the vertices' views
    # are the seam levelling's (VertexViews)
    points = np.concatenate([centroids, world])
    point_normals = np.concatenate([normals, vertex_normals(world, faces, face_normal=scaled)])
    quality = np.zeros((F, C))
    area = np.zeros((F, C))
    colour = np.zeros((len(edge_vertices), C, 3), np.float32)
    seen = np.zeros((C, N), bool)
    vertex_px = np.full((C, N, 2), np.nan)
    for c, cam in enumerate(cameras):
        if images[c] is None:
            continue
        px = vertex_px[c] = cam.project(world)
        p0, p1, p2 = (np.take(px, faces[:, k], axis=0) for k in range(3))
        # a centroid's or an edge midpoint's image is that of its corners' mean to well under a pixel on a
        # mesh whose triangles span a few pixels: one projection per vertex serves all three
        view = camera_view(cam, world, faces, points, point_normals, min_cos=min_cos, vertex_px=px,
                           points_px=np.concatenate([(p0 + p1 + p2) / 3, px]))
        seen[c] = view.visible[F:]
        u, v = p1 - p0, p2 - p0
        a = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        in_image = (px[:, 0] >= 0) & (px[:, 0] <= cam.width - 1) & (px[:, 1] >= 0) & (px[:, 1] <= cam.height - 1)
        inside = in_image[faces[:, 0]] & in_image[faces[:, 1]] & in_image[faces[:, 2]]
        ok = view.visible[:F] & inside & (a > 0)
        area[ok, c] = a[ok]
        quality[ok, c] = a[ok]
        if data_term == "gmi":
            grey = images[c].mean(axis=2)
            gy, gx = np.gradient(grey)
            magnitude = np.sqrt(gx**2 + gy**2)[..., None].repeat(3, axis=2)
            quality[ok, c] *= sample_bilinear(magnitude, view.px[:F][ok])[:, 0] + 1e-3
        midpoints = 0.5 * (np.take(px, edge_vertices[:, 0], axis=0) + np.take(px, edge_vertices[:, 1], axis=0))
        colour[:, c] = sample_bilinear(images[c], midpoints) / gains[c]
    best = quality.max(axis=1, keepdims=True)
    cost = np.where(quality > 0, 1.0 - quality / np.maximum(best, 1e-20), np.inf)
    return FrameTerms(cost, colour, area, VertexViews(seen, vertex_px))


@dataclass
class Weights:
    smoothness: float  # lambda
    truncation: float  # tau, in colour units (0-1, Euclidean over RGB)
    temporal: float  # eta


@dataclass
class TakeSelection:
    labels: np.ndarray  # (T, F) int8 camera per triangle, -1 where no camera sees it
    energy: dict[str, float]  # data, smoothness, temporal, total
    history: list[list[float]] = field(default_factory=list)  # per window: energy after each sweep
    truncated: int = 0
    unseen: int = 0  # (frame, triangle) pairs no camera sees


def _window_energy(costs, colours, edges, labels, weights, temporal: bool):
    """Data, smoothness and temporal totals of labels (W, F) over a window."""
    W = len(labels)
    lab = labels.astype(np.int64)
    has = lab >= 0
    data = float(np.take_along_axis(costs, np.maximum(lab, 0)[..., None], axis=2)[..., 0][has].sum())
    a, b = edges[:, 0], edges[:, 1]
    smooth = 0.0
    for w in range(W):
        both = has[w, a] & has[w, b]
        la, lb = lab[w, a[both]], lab[w, b[both]]
        e = np.flatnonzero(both)
        d = np.linalg.norm(colours[w][e, la] - colours[w][e, lb], axis=1)
        smooth += float((weights.smoothness * np.minimum(d, weights.truncation) * (la != lb)).sum())
    change = has[1:] & has[:-1] & (lab[1:] != lab[:-1]) if temporal else np.zeros((0,), bool)
    return data, smooth, float(weights.temporal * change.sum())


def solve_window(costs: np.ndarray, colours: np.ndarray, edges: np.ndarray, weights: Weights,
                 fixed_first: np.ndarray | None = None, max_sweeps: int = 6, temporal: bool = True):
    """Labels (W, F) of one window: costs (W, F, C), colours (W, E, C, 3), edges (E, 2) triangle pairs.
    fixed_first: labels (F,) of frame 0 held fixed (the previous window's last frame). Returns
    (labels, ExpansionResult)."""
    W, F, C = costs.shape
    feasible = np.isfinite(costs).any(axis=2)
    if fixed_first is not None:
        feasible[0] = fixed_first >= 0
    node = np.full((W, F), -1, np.int64)
    node[feasible] = np.arange(int(feasible.sum()))
    unary = costs[feasible]
    if fixed_first is not None:
        first = node[0][feasible[0]]
        unary[first] = np.inf
        unary[first, fixed_first[feasible[0]]] = 0.0  # a fixed node's own label: its cost is a constant
    pairs, kinds, where = [], [], []
    a, b = edges[:, 0], edges[:, 1]
    for w in range(W):
        both = feasible[w, a] & feasible[w, b]
        pairs.append(np.stack([node[w, a[both]], node[w, b[both]]], axis=1))
        where.append(w * len(edges) + np.flatnonzero(both))
        kinds.append(np.zeros(int(both.sum()), bool))
    if temporal:
        for w in range(1, W):
            both = feasible[w - 1] & feasible[w]
            pairs.append(np.stack([node[w - 1, both], node[w, both]], axis=1))
            where.append(np.full(int(both.sum()), -1))
            kinds.append(np.ones(int(both.sum()), bool))
    edge_nodes = np.concatenate(pairs)
    is_temporal = np.concatenate(kinds)
    colour_row = np.concatenate(where)
    flat_colours = colours.reshape(W * len(edges) * C, 3)
    # a temporal edge has no colour row: row 0 stands in, and np.where below drops what it gives
    colour_base = np.maximum(colour_row, 0) * C

    def pairwise(e: np.ndarray, la: np.ndarray, lb: np.ndarray) -> np.ndarray:
        # np.take of flat rows: fancy and boolean indexing cost several times as much on these arrays
        base = np.take(colour_base, e)
        diff = np.take(flat_colours, base + la, axis=0) - np.take(flat_colours, base + lb, axis=0)
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        differ = la != lb
        return np.where(np.take(is_temporal, e), weights.temporal * differ,
                        weights.smoothness * np.minimum(d, weights.truncation) * differ)

    fixed = None
    start = np.argmin(unary, axis=1)
    if fixed_first is not None:
        fixed = np.zeros(len(unary), bool)
        fixed[node[0][feasible[0]]] = True
    result = alpha_expansion(unary, edge_nodes, pairwise, labels=start, fixed=fixed, max_sweeps=max_sweeps)
    labels = np.full((W, F), -1, np.int64)
    labels[feasible] = result.labels
    return labels, result


def solve_take(frame_terms_at: Callable[[int], FrameTerms], frames: int, edges: np.ndarray, weights: Weights,
               window: int, method: Literal["expansion", "argmin"] = "expansion", temporal: bool = True,
               max_sweeps: int = 6, progress: Callable[[int, int], None] | None = None,
               on_window: Callable[[int, np.ndarray], None] | None = None) -> TakeSelection:
    """Labels for every frame of a take, window by window (memory of window + 1 frames).
    frame_terms_at(t) computes frame t's terms; method argmin: the best camera per triangle (no smoothness).
    on_window(first, labels (W, F)) receives each window's labels as soon as they are final."""
    labels = np.full((frames, 0), -1, np.int8)
    history, truncated, unseen = [], 0, 0
    totals = {"data": 0.0, "smoothness": 0.0, "temporal": 0.0}
    carry: FrameTerms | None = None
    carry_labels: np.ndarray | None = None
    out: list[np.ndarray] = []
    for start in range(0, frames, window):
        stop = min(frames, start + window)
        terms = [frame_terms_at(t) for t in range(start, stop)]
        unseen += sum(int((~np.isfinite(ft.cost).any(axis=1)).sum()) for ft in terms)
        if carry is not None:
            terms = [carry] + terms
        costs = np.stack([ft.cost for ft in terms])
        colours = np.stack([ft.edge_colour for ft in terms])
        if method == "argmin":
            lab = np.where(np.isfinite(costs).any(axis=2), np.argmin(costs, axis=2), -1)
        else:
            lab, result = solve_window(costs, colours, edges, weights, carry_labels, max_sweeps, temporal)
            history.append(result.history)
            truncated += result.truncated
        data, smooth, temp = _window_energy(costs, colours, edges, lab, weights, temporal)
        if carry is not None:
            # the carried frame's data and smoothness were counted with its own window
            d0, s0, _ = _window_energy(costs[:1], colours[:1], edges, lab[:1], weights, False)
            data, smooth = data - d0, smooth - s0
        totals["data"] += data
        totals["smoothness"] += smooth
        totals["temporal"] += temp
        out.append(lab[1:] if carry is not None else lab)
        if on_window:
            on_window(start, out[-1])
        carry, carry_labels = terms[-1], lab[-1]
        if progress:
            progress(stop, frames)
    labels = np.concatenate(out).astype(np.int8)
    totals["total"] = totals["data"] + totals["smoothness"] + totals["temporal"]
    return TakeSelection(labels, totals, history, truncated, unseen)


def label_change_frac(labels: np.ndarray) -> float:
    """Fraction of the triangles labelled in two consecutive frames whose camera changes."""
    both = (labels[1:] >= 0) & (labels[:-1] >= 0)
    return float((labels[1:] != labels[:-1])[both].mean()) if both.any() else 0.0
