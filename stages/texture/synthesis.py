"""Per-frame texture synthesis from a labelling: each triangle's texels sampled from its camera, seams levelled.

Given the posed mesh of a frame, a source camera per triangle (the label, -1 for none), the frame's images and the
cameras, this module builds the (size, size, 3) UV texture (conventions of stages/capture/face_rig.py: UVs in [0, 1]
with v up, row 0 of the texture = v 1, column 0 = u 0; the centre of texel (row, col) is at
u = (col + 0.5) / size, v = 1 - (row + 0.5) / size):

- texel_map rasterises the UV layout once per mesh topology: the triangle and barycentrics of every texel centre,
  plus a dilation ring (below) so that bilinear lookups never reach background texels;
- synthesize lifts each texel to the world through its triangle's posed corners, projects it through the full lens
  model of its triangle's camera (Camera.project) and samples that image bilinearly, divided by the camera's gain;
- seam_levelling is the global seam levelling of texrecon (Waechter, Moehrle, Goesele 2014; mvs-texturing's
  libs/tex/global_seam_leveling.cpp): a smooth additive correction per (vertex, camera) that makes the cameras
  agree at the seam vertices, interpolated over each triangle by synthesize.

Seam levelling energy (all colour channels at once, independently). Unknowns g[c, v] (3 channels) for every pair
(vertex v, camera c) such that some triangle labelled c has v as a corner ("c is used at v"):

    E(g) =            sum_{v, a < b used at v, colours finite}  |colours[a, v] + g[a, v] - colours[b, v] - g[b, v]|^2
           + lambda^2 sum_{edges (vi, vj) of triangles labelled c, each (vi, vj, c) once}      |g[c, vi] - g[c, vj]|^2
           + eps      sum_{(v, c) used}                                                     |g[c, v]|^2

with lambda = `smoothness` (0.1, texrecon's lambda, which multiplies its Tikhonov rows, so it enters the energy
squared) and eps = 1e-8. Compared with texrecon: (1) the seam colours are point samples of each camera at the vertex
(vertex_colours), where texrecon averages each patch's texture along the seam edges at the vertex; (2) every pair of
cameras used at a vertex gives a term, where texrecon keeps pairs that share a seam edge there (they differ only
where labels meet at a vertex without a common edge); (3) the smoothness edges are those of triangles labelled c,
where texrecon takes any mesh edge whose two ends both use c; (4) the null space (a constant per connected patch
graph) is fixed by the tiny ridge eps instead of subtracting the mean of the CG solution. eps is small against the
smoothness stiffness (a correction decays over ~lambda / sqrt(eps) = 1000 edges because of it), so away from the
seams each correction is, as in texrecon, the harmonic continuation of its seam values. The normal equations are
solved by one sparse LU (SuperLU, no pivoting: the matrix is positive definite) for the three channels together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from calibration.camera import Camera
from stages.imaging import sample_bilinear

_INSIDE_TOL = 1e-10        # barycentric slack: texel centres on a shared edge count as inside (ties: either triangle)
_DEGENERATE_AREA = 1e-9    # twice the UV area, in texel units squared, below which a triangle is skipped
_BATCH = 4_000_000         # candidate (texel, triangle) pairs per rasterisation batch: bounds the memory
_RIDGE = 1e-8              # eps of the seam levelling energy (see the module docstring)


@dataclass
class TexelMap:
    """Which triangle covers each texel of a (size, size) UV texture, and where in it.

    Texels are listed in row-major order. A dilation texel (centre outside every triangle, see texel_map) has
    barycentrics with a negative weight: those of its centre, extrapolated on its nearest triangle's plane.
    """

    size: int
    rows: np.ndarray   # (M,) int texel row (row 0 = v 1)
    cols: np.ndarray   # (M,) int texel column (col 0 = u 0)
    face: np.ndarray   # (M,) int triangle id
    bary: np.ndarray   # (M, 3) float barycentric weights of the texel centre in that triangle (sum 1)


def texel_map(uvs: np.ndarray, faces: np.ndarray, size: int, *, dilation: float = 1.0) -> TexelMap:
    """Rasterise the UV layout (uvs (N, 2) per vertex, faces (F, 3)) on a (size, size) texture.

    Every texel whose centre lies in a triangle (edges included; a centre on an edge shared by two triangles goes to
    either) is assigned to it. A texel covered by no triangle whose centre is within Chebyshev distance `dilation`
    (in texels, strictly) of some triangle is assigned to the nearest such triangle, with the barycentrics of its
    centre extrapolated (they sum to 1, one or two are negative). With the default dilation of one texel this is
    exactly the set of texels a bilinear lookup at any point inside a triangle reads with non-zero weight, so seams of
    the UV atlas never blend in background (half a texel, i.e. the texels whose square touches a triangle, is not
    enough: a lookup on an edge reads texels whose centres lie 0.5 to 1 texel outside it with weights up to 1/2).
    Triangles degenerate in UV are skipped. Vectorised over all (texel, triangle-bounding-box) candidates, in
    batches of a few million.
    """
    uvs = np.asarray(uvs, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    # texel space: x along columns, y along rows, texel (row, col) centred at (col, row)
    p = np.stack([uvs[:, 0] * size - 0.5, (1.0 - uvs[:, 1]) * size - 0.5], axis=1)
    tri = p[faces]                                                   # (F, 3, 2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]                  # twice the signed area
    keep = np.isfinite(det) & (np.abs(det) > _DEGENERATE_AREA)
    ids, tri, e1, e2, det = np.flatnonzero(keep), tri[keep], e1[keep], e2[keep], det[keep]
    if not len(ids):
        empty = np.zeros(0, dtype=np.int64)
        return TexelMap(size=size, rows=empty, cols=empty, face=empty, bary=np.zeros((0, 3)))
    # barycentrics l1, l2 as affine functions of the texel centre (x, y), per triangle
    ax, ay = tri[:, 0, 0], tri[:, 0, 1]
    affine = np.stack([e2[:, 1], -e2[:, 0], ay * e2[:, 0] - ax * e2[:, 1],
                       -e1[:, 1], e1[:, 0], ax * e1[:, 1] - ay * e1[:, 0]], axis=1) / det[:, None]
    # the Chebyshev distance past the edge opposite corner k is -l_k |det| / (|ex| + |ey|) of that edge
    opposite = np.stack([tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2], tri[:, 1] - tri[:, 0]], axis=1)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    per_triangle = np.concatenate([affine, np.abs(det)[:, None] / np.abs(opposite).sum(axis=2), lo, hi], axis=1)
    c0 = np.clip(np.ceil(lo - dilation), 0, size).astype(np.int64)
    c1 = np.clip(np.floor(hi + dilation), -1, size - 1).astype(np.int64)
    n_cols, n_rows = np.maximum(c1[:, 0] - c0[:, 0] + 1, 0), np.maximum(c1[:, 1] - c0[:, 1] + 1, 0)
    counts = n_cols * n_rows
    ends = np.cumsum(counts)
    # batch boundaries over triangles so that each batch holds about _BATCH candidates (a triangle is never split)
    cuts = np.unique(np.concatenate([[0], np.searchsorted(ends, np.arange(_BATCH, ends[-1], _BATCH)), [len(counts)]]))
    inner, outer = [], []
    for start, stop in zip(cuts[:-1], cuts[1:]):
        # candidate k of the batch: triangle t, the local-th texel of its (clipped, grown) bounding box
        n = counts[start:stop]
        t = np.repeat(np.arange(start, stop), n)
        local = np.arange(len(t)) - np.repeat(np.cumsum(n) - n, n)
        x = np.repeat(c0[start:stop, 0], n) + local % np.repeat(n_cols[start:stop], n)
        y = np.repeat(c0[start:stop, 1], n) + local // np.repeat(n_cols[start:stop], n)
        g = per_triangle[t]
        l1 = g[:, 0] * x + g[:, 1] * y + g[:, 2]
        l2 = g[:, 3] * x + g[:, 4] * y + g[:, 5]
        l0 = 1.0 - l1 - l2
        key = y * size + x
        # (element-wise minima and maxima: numpy's reductions over a short last axis are several times slower)
        inside = np.flatnonzero(np.minimum(np.minimum(l0, l1), l2) >= -_INSIDE_TOL)
        inner.append((key[inside], ids[t[inside]], np.stack([l0[inside], l1[inside], l2[inside]], axis=1)))
        # Chebyshev distance of the centre to the triangle: the Minkowski sum of a triangle and a square is bounded by
        # the triangle's three edge lines (shifted by the square's support) and its bounding box (grown by the square)
        dist = np.maximum(np.maximum(np.maximum(-l0 * g[:, 6], -l1 * g[:, 7]), -l2 * g[:, 8]),
                          np.maximum(np.maximum(g[:, 9] - x, x - g[:, 11]), np.maximum(g[:, 10] - y, y - g[:, 12])))
        near = np.flatnonzero(dist < dilation)
        near = near[np.minimum(np.minimum(l0[near], l1[near]), l2[near]) < -_INSIDE_TOL]
        outer.append((key[near], ids[t[near]], np.stack([l0[near], l1[near], l2[near]], axis=1), dist[near]))
    key, face, bary = (np.concatenate([b[i] for b in inner]) for i in range(3))
    owner = np.full(size * size, -1, dtype=np.int64)
    owner[key] = np.arange(len(key))           # one of the triangles containing the centre wins (ties: any one)
    chosen = owner[owner >= 0]
    key, face, bary = key[chosen], face[chosen], bary[chosen]
    okey, oface, obary, odist = (np.concatenate([b[i] for b in outer]) for i in range(4))
    free = owner[okey] < 0
    okey, oface, obary, odist = okey[free], oface[free], obary[free], odist[free]
    order = np.lexsort((odist, okey))          # the nearest triangle first for each uncovered texel
    first = order[np.r_[True, okey[order][1:] != okey[order][:-1]]] if len(order) else order
    key, face, bary = (np.concatenate(pair) for pair in ((key, okey[first]), (face, oface[first]), (bary, obary[first])))
    order = np.argsort(key)
    key, face, bary = key[order], face[order], bary[order]
    return TexelMap(size=size, rows=key // size, cols=key % size, face=face.astype(np.int64), bary=bary)


def vertex_colours(vertices: np.ndarray, cameras: list[Camera], images: list[np.ndarray | None],
                   visible: np.ndarray, px: np.ndarray | None = None) -> np.ndarray:
    """Each vertex's colour in each camera (C, N, 3) float64, raw (not divided by gains): bilinear at its projection
    (px (C, N, 2), where the caller has it); NaN where visible[c, v] is False or images[c] is None."""
    vertices = np.asarray(vertices, dtype=np.float64)
    out = np.full((len(cameras), len(vertices), 3), np.nan)
    for c, (camera, image) in enumerate(zip(cameras, images)):
        seen = np.flatnonzero(visible[c])
        if image is None or not len(seen):
            continue
        out[c, seen] = sample_bilinear(image, camera.project(vertices[seen]) if px is None else px[c, seen])
    return out


def _used(faces: np.ndarray, labels: np.ndarray, n_cameras: int, n_vertices: int) -> np.ndarray:
    """(N, C) bool: camera c is the label of some triangle with corner v."""
    used = np.zeros((n_vertices, n_cameras), dtype=bool)
    labelled = labels >= 0
    used[faces[labelled].ravel(), np.repeat(labels[labelled], 3)] = True
    return used


def _seam_pairs(used: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v, a, b) for every vertex v and pair of cameras a < b both used at v."""
    seam = np.flatnonzero(used.sum(axis=1) >= 2)
    u = used[seam]
    upper = np.triu(np.ones((used.shape[1],) * 2, dtype=bool), 1)
    i, a, b = np.nonzero(u[:, :, None] & u[:, None, :] & upper)
    return seam[i], a, b


def seam_levelling(faces: np.ndarray, labels: np.ndarray, colours: np.ndarray, smoothness: float = 0.1) -> np.ndarray:
    """Additive corrections (C, N, 3) per (camera, vertex) that level the seams of the labelling (texrecon's global
    seam levelling; the energy and its weights are in the module docstring); 0 where camera c is not used at v.

    faces (F, 3), labels (F,) camera per triangle (-1: none), colours (C, N, 3) from vertex_colours divided by the
    gains. A seam term whose colours are not finite (a camera that does not see the vertex) is left out.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    labels = np.asarray(labels, dtype=np.int64)
    colours = np.asarray(colours, dtype=np.float64)
    n_cameras, n_vertices = colours.shape[:2]
    used = _used(faces, labels, n_cameras, n_vertices)
    corrections = np.zeros((n_cameras, n_vertices, 3))
    flat = np.flatnonzero(used.ravel())                  # unknowns, in (vertex, camera) order
    if not len(flat):
        return corrections
    index = np.full(used.size, -1, dtype=np.int64)
    index[flat] = np.arange(len(flat))
    index = index.reshape(used.shape)

    v, a, b = _seam_pairs(used)
    diff = colours[b, v] - colours[a, v]                 # g[a] - g[b] should equal it
    finite = np.isfinite(diff).all(axis=1)
    v, a, b, diff = v[finite], a[finite], b[finite], diff[finite]
    if not len(v):
        return corrections
    rows = np.repeat(np.arange(len(v)), 2)
    A = sp.csr_matrix((np.tile([1.0, -1.0], len(v)), (rows, np.stack([index[v, a], index[v, b]], 1).ravel())),
                      shape=(len(v), len(flat)))

    # smoothness: each edge of a labelled triangle once per label
    labelled = labels >= 0
    f, lab = faces[labelled], labels[labelled]
    ends = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    ends.sort(axis=1)
    key = np.unique((ends[:, 0] * n_vertices + ends[:, 1]) * n_cameras + np.tile(lab, 3))
    c = key % n_cameras
    vi, vj = (key // n_cameras) // n_vertices, (key // n_cameras) % n_vertices
    G = sp.csr_matrix((np.tile([smoothness, -smoothness], len(key)),
                       (np.repeat(np.arange(len(key)), 2), np.stack([index[vi, c], index[vj, c]], 1).ravel())),
                      shape=(len(key), len(flat)))

    normal = (A.T @ A + G.T @ G + _RIDGE * sp.identity(len(flat))).tocsc()
    # symmetric positive definite: a minimum-degree ordering of A + A^T and no pivoting (pivoting costs ~8x here)
    lu = spla.splu(normal, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    x = lu.solve(np.ascontiguousarray(A.T @ diff))
    corrections[flat % n_cameras, flat // n_cameras] = x
    return corrections


def synthesize(texmap: TexelMap, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, cameras: list[Camera],
               images: list[np.ndarray | None], gains: np.ndarray,
               corrections: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The frame's texture (size, size, 3) float32 and which texels were filled (size, size) bool.

    vertices (N, 3) the posed mesh in the world, labels (F,) camera per triangle (-1: none), images (H, W, 3) float32
    in [0, 1] per camera (None: missing), gains (C, 3): the texture is image / gain, plus the seam corrections (C, N, 3)
    of the triangle's camera interpolated over its corners. Texels of unlabelled triangles, of cameras without an image,
    or sampled at non-finite pixels stay 0 and unfilled. Values are not clipped.
    """
    size = texmap.size
    texture = np.zeros((size, size, 3), dtype=np.float32)
    filled = np.zeros((size, size), dtype=bool)
    vertices = np.asarray(vertices, dtype=np.float64)
    corners = np.asarray(faces, dtype=np.int64)[texmap.face]          # (M, 3)
    label = np.asarray(labels)[texmap.face]
    gains = np.asarray(gains, dtype=np.float64)
    for c in np.unique(label[label >= 0]):
        if images[c] is None:
            continue
        sel = np.flatnonzero(label == c)
        bary = texmap.bary[sel]
        world = np.einsum("mk,mkd->md", bary, vertices[corners[sel]])
        colour = sample_bilinear(images[c], cameras[c].project(world)) / gains[c].astype(np.float32)
        if corrections is not None:
            colour += np.einsum("mk,mkd->md", bary, corrections[c][corners[sel]]).astype(np.float32)
        ok = np.isfinite(colour).all(axis=1)
        r, q = texmap.rows[sel[ok]], texmap.cols[sel[ok]]
        texture[r, q] = colour[ok]
        filled[r, q] = True
    return texture, filled


def seam_error(faces: np.ndarray, labels: np.ndarray, colours: np.ndarray, corrections: np.ndarray | None = None) -> float:
    """Mean absolute colour difference (mean over the three channels, then over the terms) between the cameras used at
    each seam vertex, of colours (+ corrections), over every (vertex, camera pair) term with finite colours; NaN if
    there is none."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    colours = np.asarray(colours, dtype=np.float64)
    if corrections is not None:
        colours = colours + corrections
    used = _used(faces, np.asarray(labels, dtype=np.int64), colours.shape[0], colours.shape[1])
    v, a, b = _seam_pairs(used)
    d = np.abs(colours[a, v] - colours[b, v]).mean(axis=1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if len(d) else float("nan")
