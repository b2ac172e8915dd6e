"""Texture synthesis: UV rasterisation, bilinear sampling, per-camera vertex colours, synthesis from a labelling on an
analytically rendered scene, and texrecon-style global seam levelling (against a dense solve of its stated energy)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial import Delaunay

from calibration.camera import Camera
from stages.capture.studio import look_at
from stages.imaging import sample_bilinear
from stages.texture.synthesis import (
    TexelMap,
    seam_error,
    seam_levelling,
    synthesize,
    texel_map,
    vertex_colours,
)

HALF = 0.1            # the plane square is [-HALF, HALF]^2 at z = 0, its UVs (x, y) mapped onto [0, 1]^2
QUADS = 40
SIZE = 128            # texture size: a texel is 1.6 mm, about 2.8 pixels in the cameras
GAINS = np.array([[1.0, 1.0, 1.0], [1.15, 0.9, 1.05], [0.85, 1.1, 0.95]])
OFFSET = np.array([0.08, 0.0, 0.0])   # camera 1's additive colour error in the seam tests


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Two counter-clockwise triangles per quad of a (rows + 1, cols + 1) vertex grid, x along columns, y along rows."""
    ids = np.arange((rows + 1) * (cols + 1)).reshape(rows + 1, cols + 1)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _grid_uvs(rows: int, cols: int, box=(0.0, 0.0, 1.0, 1.0)) -> np.ndarray:
    u0, v0, u1, v1 = box
    u, v = np.meshgrid(np.linspace(u0, u1, cols + 1), np.linspace(v0, v1, rows + 1))
    return np.stack([u.ravel(), v.ravel()], 1)


def _pattern(points: np.ndarray) -> np.ndarray:
    """The scene's colour (P, 3) at world points on the plane: smooth, different per channel."""
    x, y = points[:, 0], points[:, 1]
    return np.stack([0.5 + 0.3 * np.sin(2 * np.pi * x / 0.09), 0.5 + 0.25 * np.cos(2 * np.pi * y / 0.13 + 0.4),
                     0.45 + 0.2 * np.sin(2 * np.pi * (x + y) / 0.15)], 1)


def _render(camera: Camera, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The camera's image: each pixel's ray (through the lens model) meets the plane z = 0, its colour there."""
    px = np.stack(np.meshgrid(np.arange(camera.width), np.arange(camera.height)), -1).reshape(-1, 2).astype(float)
    rays = camera.unproject(px) @ camera.R               # camera frame to world: R^T ray, as row vectors
    s = -camera.centre[2] / rays[:, 2]
    points = camera.centre + s[:, None] * rays
    return (_pattern(points) * gain + offset).reshape(camera.height, camera.width, 3).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    """A finely triangulated square facing three cameras with a little barrel distortion; clean images, and the
    same with camera 1's colours offset by OFFSET."""
    xs = np.linspace(-HALF, HALF, QUADS + 1)
    X, Y = np.meshgrid(xs, xs)
    vertices = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    uvs = (vertices[:, :2] + HALF) / (2 * HALF)
    faces = _grid_faces(QUADS, QUADS)
    cameras = []
    for i, az in enumerate((-0.5, 0.0, 0.45)):
        R, t = look_at(np.array([0.5 * np.sin(az), 0.04 * (i - 1), 0.5 * np.cos(az)]), np.zeros(3))
        K = np.array([[900.0, 0, 319.5], [0, 900, 239.5], [0, 0, 1]])
        cameras.append(Camera(f"c{i}", 640, 480, K, np.array([-0.05, 0.01, 0.0, 0.0]), R, t))
    images = [_render(c, g, 0.0) for c, g in zip(cameras, GAINS)]
    offset = [images[0], _render(cameras[1], GAINS[1], OFFSET), images[2]]
    return dict(vertices=vertices, uvs=uvs, faces=faces, cameras=cameras, images=images, offset_images=offset,
                texmap=texel_map(uvs, faces, SIZE))


def _texel_points(texmap: TexelMap) -> np.ndarray:
    """The world point of each texel centre on the plane, from its (row, col) alone (not from the barycentrics)."""
    u, v = (texmap.cols + 0.5) / texmap.size, 1 - (texmap.rows + 0.5) / texmap.size
    return np.stack([u * 2 * HALF - HALF, v * 2 * HALF - HALF, np.zeros_like(u)], 1)


def _covered(texmap: TexelMap) -> np.ndarray:
    return texmap.bary.min(axis=1) >= -1e-9


def _centres(size: int) -> np.ndarray:
    rows, cols = np.mgrid[0:size, 0:size]
    return np.stack([(cols + 0.5) / size, 1 - (rows + 0.5) / size], -1).reshape(-1, 2)


# --- texel_map ---

def test_texel_map_on_a_grid_covers_its_uv_area_and_reconstructs_the_centres():
    box = (0.1, 0.2, 0.9, 0.7)                              # area 0.4
    uvs, faces = _grid_uvs(30, 45, box), _grid_faces(30, 45)
    size = 256
    tm = texel_map(uvs, faces, size)
    covered = _covered(tm)
    assert abs(covered.sum() / size**2 - 0.4) < 0.02 * 0.4
    centres = _centres(size)[tm.rows * size + tm.cols]
    np.testing.assert_allclose(tm.bary.sum(axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.einsum("mk,mkd->md", tm.bary, uvs[faces[tm.face]]), centres, atol=1e-9)
    # exactly the centres inside the box are covered; the one-texel ring outside it is the dilation
    inside = ((centres[:, 0] >= box[0]) & (centres[:, 0] <= box[2]) & (centres[:, 1] >= box[1]) & (centres[:, 1] <= box[3]))
    np.testing.assert_array_equal(covered, inside)
    lo, hi = np.array(box[:2]), np.array(box[2:])
    assert inside.sum() == (np.floor(size * hi - 0.5) - np.ceil(size * lo - 0.5) + 1).prod()
    grown = (size * (box[2] - box[0]) + 2) * (size * (box[3] - box[1]) + 2) / size**2
    assert abs(len(tm.rows) / size**2 - grown) < 0.02 * grown
    assert len(np.unique(tm.rows * size + tm.cols)) == len(tm.rows)


def test_texel_map_of_a_random_triangulation_matches_a_point_locator_and_covers_bilinear_footprints():
    rng = np.random.default_rng(0)
    uvs = rng.uniform(0.1, 0.9, (400, 2))
    faces = Delaunay(uvs).simplices
    # two degenerate triangles (a repeated corner, collinear corners) are skipped without harm
    faces = np.concatenate([faces, [[0, 0, 1], [0, 1, 1]]])
    size = 128
    tm = texel_map(uvs, faces, size)
    assert np.isin(tm.face, np.arange(len(faces) - 2)).all()
    assigned = np.zeros(size * size, bool)
    assigned[tm.rows * size + tm.cols] = True
    truth = Delaunay(uvs).find_simplex(_centres(size)) >= 0
    assert truth.sum() > 5000
    assert assigned[truth].all()                                          # every texel inside some triangle is assigned
    np.testing.assert_array_equal(_covered(tm), truth[tm.rows * size + tm.cols])
    np.testing.assert_allclose(np.einsum("mk,mkd->md", tm.bary, uvs[faces[tm.face]]),
                               _centres(size)[tm.rows * size + tm.cols], atol=1e-9)
    # any bilinear lookup at a point inside a triangle reads only assigned texels
    f = rng.integers(0, len(faces) - 2, 50_000)
    p = np.einsum("mk,mkd->md", rng.dirichlet([1, 1, 1], len(f)), uvs[faces[f]])
    x, y = np.floor(p[:, 0] * size - 0.5).astype(int), np.floor((1 - p[:, 1]) * size - 0.5).astype(int)
    for dx, dy in itertools.product((0, 1), (0, 1)):
        assert assigned[(y + dy) * size + x + dx].all()
    # and the dilation is no wider than that: a dilated texel is within one texel (Chebyshev) of the triangulation
    dilated = ~_covered(tm)
    corners = uvs[faces[tm.face[dilated]]] * [size, -size] + [-0.5, size - 0.5]   # texel space (x = col, y = row)
    s = np.linspace(0, 1, 401)[:, None]
    boundary = np.concatenate([corners[:, i, None] * (1 - s) + corners[:, (i + 1) % 3, None] * s for i in range(3)], 1)
    centre = np.stack([tm.cols[dilated], tm.rows[dilated]], 1)[:, None]
    chebyshev = np.abs(boundary - centre).max(axis=2).min(axis=1)
    assert dilated.sum() > 100
    assert chebyshev.max() < 1 and chebyshev.min() > 0


def test_texel_map_without_triangles_is_empty():
    tm = texel_map(np.zeros((3, 2)), np.array([[0, 1, 2]]), 64)
    assert len(tm.rows) == len(tm.face) == 0 and tm.bary.shape == (0, 3)


# --- sampling and vertex colours ---

def test_sample_bilinear_is_exact_on_affine_images_and_clamps_at_the_border():
    h, w = 7, 9
    y, x = np.mgrid[0:h, 0:w]
    image = np.stack([0.1 + 0.05 * x, 0.2 + 0.03 * y, 0.01 * x + 0.02 * y], -1).astype(np.float32)
    rng = np.random.default_rng(1)
    px = rng.uniform([0, 0], [w - 1, h - 1], (500, 2))
    expect = np.stack([0.1 + 0.05 * px[:, 0], 0.2 + 0.03 * px[:, 1], 0.01 * px[:, 0] + 0.02 * px[:, 1]], 1)
    out = sample_bilinear(image, px)
    assert out.dtype == np.float32 and out.shape == (500, 3)
    np.testing.assert_allclose(out, expect, atol=1e-6)
    np.testing.assert_allclose(sample_bilinear(image, np.array([[-3.0, 2.5], [w + 4.0, -1.0], [w - 1.0, h - 1.0]])),
                               sample_bilinear(image, np.array([[0.0, 2.5], [w - 1.0, 0.0], [w - 1.0, h - 1.0]])))
    assert np.isnan(sample_bilinear(image, np.array([[np.nan, 1.0]]))).all()


def test_vertex_colours_are_nan_where_unseen_or_without_image(scene):
    v, cams = scene["vertices"], scene["cameras"]
    rng = np.random.default_rng(2)
    visible = rng.random((3, len(v))) < 0.7
    images = [scene["images"][0], None, scene["images"][2]]
    colours = vertex_colours(v, cams, images, visible)
    assert colours.shape == (3, len(v), 3)
    assert np.isnan(colours[1]).all()
    for c in (0, 2):
        assert np.isnan(colours[c, ~visible[c]]).all()
        np.testing.assert_allclose(colours[c, visible[c]], sample_bilinear(images[c], cams[c].project(v[visible[c]])))
        np.testing.assert_allclose(colours[c, visible[c]] / GAINS[c], _pattern(v[visible[c]]), atol=1e-3)


# --- synthesis ---

def _interior(texmap: TexelMap, margin: float = 0.03) -> np.ndarray:
    u, v = (texmap.cols + 0.5) / texmap.size, 1 - (texmap.rows + 0.5) / texmap.size
    return _covered(texmap) & (u > margin) & (u < 1 - margin) & (v > margin) & (v < 1 - margin)


def test_synthesis_from_one_camera_recovers_the_pattern(scene):
    tm = scene["texmap"]
    labels = np.zeros(len(scene["faces"]), int)
    for c in range(3):
        tex, filled = synthesize(tm, scene["vertices"], scene["faces"], labels + c, scene["cameras"], scene["images"], GAINS)
        assert tex.dtype == np.float32 and tex.shape == (SIZE, SIZE, 3)
        assert filled[tm.rows, tm.cols].all() and filled.sum() == len(tm.rows)
        err = np.abs(tex[tm.rows, tm.cols] - _pattern(_texel_points(tm)))[_interior(tm)]
        assert err.max() < 1 / 255 and err.mean() < 2e-4


def test_synthesis_from_mixed_cameras_recovers_the_pattern_and_leaves_unlabelled_texels_empty(scene):
    tm, faces = scene["texmap"], scene["faces"]
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 3, len(faces))               # every triangle a seam
    labels[:40] = -1
    tex, filled = synthesize(tm, scene["vertices"], faces, labels, scene["cameras"], scene["images"], GAINS)
    labelled = labels[tm.face] >= 0
    err = np.abs(tex[tm.rows, tm.cols] - _pattern(_texel_points(tm)))[_interior(tm) & labelled]
    assert err.max() < 1 / 255
    assert not filled[tm.rows[~labelled], tm.cols[~labelled]].any()
    assert (tex[tm.rows[~labelled], tm.cols[~labelled]] == 0).all()
    assert filled[tm.rows[labelled], tm.cols[labelled]].all()
    # a camera without an image leaves its texels empty
    _, filled = synthesize(tm, scene["vertices"], faces, labels, scene["cameras"], [scene["images"][0], None,
                                                                                    scene["images"][2]], GAINS)
    assert not filled[tm.rows[labels[tm.face] == 1], tm.cols[labels[tm.face] == 1]].any()
    assert filled[tm.rows[labels[tm.face] == 2], tm.cols[labels[tm.face] == 2]].all()


# --- seam levelling ---

def _halves(faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Camera 0 left of x = 0, camera 1 right of it: a straight seam along a grid line."""
    return (vertices[faces].mean(axis=1)[:, 0] > 0).astype(int)


def _seam_step(tex: np.ndarray, band: int = 4) -> np.ndarray:
    """The step (3,) of the texture's error across the seam column line u = 0.5, rows away from the borders."""
    rows = slice(8, SIZE - 8)
    tm_points = np.stack(np.meshgrid((np.arange(SIZE) + 0.5) / SIZE, 1 - (np.arange(SIZE) + 0.5) / SIZE), -1)
    world = np.concatenate([tm_points * 2 * HALF - HALF, np.zeros((SIZE, SIZE, 1))], -1)
    err = tex - _pattern(world.reshape(-1, 3)).reshape(SIZE, SIZE, 3)
    left = err[rows, SIZE // 2 - band:SIZE // 2].mean(axis=(0, 1))
    right = err[rows, SIZE // 2:SIZE // 2 + band].mean(axis=(0, 1))
    return right - left


def test_seam_levelling_removes_an_additive_colour_error(scene):
    v, faces, cams, images = scene["vertices"], scene["faces"], scene["cameras"], scene["offset_images"]
    labels = _halves(faces, v)
    colours = vertex_colours(v, cams, images, np.ones((3, len(v)), bool)) / GAINS[:, None]
    delta = OFFSET / GAINS[1]                              # the error in camera 1's gain-corrected colours
    before = seam_error(faces, labels, colours)
    assert before == pytest.approx(np.abs(delta).mean(), rel=0.03)
    corrections = seam_levelling(faces, labels, colours)
    assert corrections.shape == colours.shape
    after = seam_error(faces, labels, colours, corrections)
    assert after < 0.1 * before
    # zero where unused (camera 2 is nobody's label), one level per patch, split evenly (the ridge's minimum norm)
    used0, used1 = np.unique(faces[labels == 0]), np.unique(faces[labels == 1])
    assert (corrections[2] == 0).all()
    assert (np.delete(corrections[0], used0, axis=0) == 0).all() and (np.delete(corrections[1], used1, axis=0) == 0).all()
    assert corrections[0, used0].std(axis=0).max() < 0.03 * delta[0]
    assert corrections[1, used1].std(axis=0).max() < 0.03 * delta[0]
    np.testing.assert_allclose(corrections[0, used0].mean(axis=0), delta / 2, atol=0.03 * delta[0])
    np.testing.assert_allclose(corrections[1, used1].mean(axis=0), -delta / 2, atol=0.03 * delta[0])
    # no step across the seam in the texture once corrected
    tm = scene["texmap"]
    raw, _ = synthesize(tm, v, faces, labels, cams, images, GAINS)
    levelled, filled = synthesize(tm, v, faces, labels, cams, images, GAINS, corrections)
    np.testing.assert_allclose(_seam_step(raw), delta, atol=0.05 * delta[0])
    assert np.abs(_seam_step(levelled)).max() < 0.05 * delta[0]


def test_seam_levelling_of_three_cameras_with_unseen_seam_vertices(scene):
    v, faces, cams = scene["vertices"], scene["faces"], scene["cameras"]
    images = [scene["images"][0], scene["offset_images"][1], _render(cams[2], GAINS[2], np.array([0.0, -0.05, 0.03]))]
    centroid = v[faces].mean(axis=1)
    labels = np.digitize(centroid[:, 0], [-0.03, 0.04])    # three vertical stripes
    labels[(centroid[:, 1] > 0.08)] = -1                  # a band without a camera
    visible = np.ones((3, len(v)), bool)
    visible[1, np.abs(v[:, 0] + 0.03) + np.abs(v[:, 1]) < 0.02] = False   # camera 1 misses part of its left seam
    colours = vertex_colours(v, cams, images, visible) / GAINS[:, None]
    before = seam_error(faces, labels, colours)
    corrections = seam_levelling(faces, labels, colours)
    assert np.isfinite(corrections).all()
    assert seam_error(faces, labels, colours, corrections) < 0.1 * before
    # texels of all three patches agree with the pattern up to one common level per channel
    tm = scene["texmap"]
    tex, filled = synthesize(tm, v, faces, labels, cams, images, GAINS, corrections)
    keep = _interior(tm) & (labels[tm.face] >= 0)
    err = tex[tm.rows, tm.cols][keep] - _pattern(_texel_points(tm))[keep]
    spread = [np.ptp(np.array([err[labels[tm.face][keep] == c].mean(axis=0) for c in range(3)])[:, k]) for k in range(3)]
    assert max(spread) < 0.005


def test_seam_levelling_without_seams_changes_nothing(scene):
    v, faces = scene["vertices"], scene["faces"]
    colours = np.random.default_rng(4).uniform(size=(3, len(v), 3))
    labels = np.zeros(len(faces), int)
    assert np.isnan(seam_error(faces, labels, colours))
    assert (seam_levelling(faces, labels, colours) == 0).all()
    assert (seam_levelling(faces, np.full(len(faces), -1), colours) == 0).all()


def test_seam_levelling_minimises_the_documented_energy():
    """A dense least-squares solve of the energy written out term by term (loops are fine here) on a small mesh."""
    rows, cols, n_cam, smooth, ridge = 4, 5, 3, 0.3, 1e-8
    faces = _grid_faces(rows, cols)
    n = (rows + 1) * (cols + 1)
    rng = np.random.default_rng(5)
    labels = rng.integers(-1, n_cam, len(faces))
    colours = rng.uniform(size=(n_cam, n, 3))
    colours[1, 7] = np.nan
    unknowns = sorted({(int(vert), int(lab)) for f, lab in zip(faces, labels) if lab >= 0 for vert in f})
    col = {k: i for i, k in enumerate(unknowns)}
    A, b = [], []
    for vert in range(n):
        cams = sorted(c for (w, c) in unknowns if w == vert)
        for ca, cb in itertools.combinations(cams, 2):
            if np.isfinite(colours[ca, vert]).all() and np.isfinite(colours[cb, vert]).all():
                row = np.zeros(len(unknowns))
                row[col[vert, ca]], row[col[vert, cb]] = 1, -1
                A.append(row)
                b.append(colours[cb, vert] - colours[ca, vert])
    edges = {(min(f[i], f[(i + 1) % 3]), max(f[i], f[(i + 1) % 3]), lab) for f, lab in zip(faces, labels) if lab >= 0
             for i in range(3)}
    for vi, vj, lab in edges:
        row = np.zeros(len(unknowns))
        row[col[vi, lab]], row[col[vj, lab]] = smooth, -smooth
        A.append(row)
        b.append(np.zeros(3))
    A = np.vstack([np.array(A), np.sqrt(ridge) * np.eye(len(unknowns))])
    b = np.vstack([np.array(b), np.zeros((len(unknowns), 3))])
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    expect = np.zeros((n_cam, n, 3))
    for (vert, c), i in col.items():
        expect[c, vert] = x[i]
    np.testing.assert_allclose(seam_levelling(faces, labels, colours, smoothness=smooth), expect, atol=1e-6)
