"""UV seams (stages/mesh_geometry.py): splitting a mesh at them, writing it back welded, and the topology that
crosses them (vertex normals, the texture's triangle adjacency)."""

from __future__ import annotations

import numpy as np
from conftest import shared_dataset

from stages.capture.face_rig import FaceRig, load_face_rig, read_obj, write_face_rig
from stages.mesh_geometry import split_seams, vertex_normals, weld_of
from stages.texture.selection import adjacency

COLUMNS = 6


def _band() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed band of COLUMNS quads around the y axis (vertices k and COLUMNS + k: column k, bottom and top), faces
    outward, and corner UVs unrolled around it: u = k / COLUMNS, so column 0 has u 0 on one side of the last quad and
    u 1 on the other. Returns (vertices (2 COLUMNS, 3), faces (2 COLUMNS, 3), corner_uvs (2 COLUMNS, 3, 2))."""
    angle = 2 * np.pi * np.arange(COLUMNS) / COLUMNS
    ring = np.stack([np.sin(angle), np.zeros(COLUMNS), np.cos(angle)], axis=1)
    vertices = np.concatenate([ring, ring + [0, 1, 0]])
    k = np.arange(COLUMNS)
    nxt = (k + 1) % COLUMNS
    faces = np.concatenate([np.stack([k, nxt, COLUMNS + nxt], 1), np.stack([k, COLUMNS + nxt, COLUMNS + k], 1)])
    u_k, u_next = k / COLUMNS, (k + 1) / COLUMNS  # the last quad's right edge is u = 1, not column 0's u = 0
    lower = np.stack([np.stack([u_k, np.zeros(COLUMNS)], 1), np.stack([u_next, np.zeros(COLUMNS)], 1),
                      np.stack([u_next, np.ones(COLUMNS)], 1)], 1)
    upper = np.stack([np.stack([u_k, np.zeros(COLUMNS)], 1), np.stack([u_next, np.ones(COLUMNS)], 1),
                      np.stack([u_k, np.ones(COLUMNS)], 1)], 1)
    return vertices, faces.astype(np.int32), np.concatenate([lower, upper])


def test_split_seams_gives_each_corner_its_uv_and_appends_the_copies():
    vertices, faces, corner_uvs = _band()
    source, split, uvs = split_seams(faces, corner_uvs, len(vertices))
    n = len(vertices)
    # column 0's two vertices have u 0 and u 1: one copy each, appended in the order their corners come
    np.testing.assert_array_equal(source, np.concatenate([np.arange(n), [0, COLUMNS]]))
    np.testing.assert_array_equal(uvs[split], corner_uvs)
    np.testing.assert_array_equal(source[split], faces)  # the weld gives the band back
    # each keeps the UV its first corner lists: vertex 0 in quad 0 (u 0), vertex COLUMNS in quad 5's lower
    # triangle (u 1), which comes before the upper triangles
    np.testing.assert_array_equal(uvs[[0, COLUMNS]], [[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_array_equal(uvs[n:], [[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(weld_of(source), source)  # appended copies: the source is the weld
    # no seam, no copy; equal UVs listed twice are one UV
    flat = split_seams(faces, np.zeros_like(corner_uvs), n)
    np.testing.assert_array_equal(flat[0], np.arange(n))
    np.testing.assert_array_equal(flat[1], faces)


def test_weld_of_names_the_first_copy_in_any_order():
    np.testing.assert_array_equal(weld_of(np.array([5, 2, 5, 7, 2, 2])), [0, 1, 0, 3, 1, 1])


def test_a_split_rig_written_welded_reads_back_with_the_same_numbering(tmp_path):
    vertices, faces, corner_uvs = _band()
    source, split, uvs = split_seams(faces, corner_uvs, len(vertices))
    delta = np.zeros_like(vertices)
    delta[:, 1] = 0.01 * np.arange(len(vertices))
    rig = FaceRig(vertices=vertices[source], faces=split, uvs=uvs, targets={"lift": delta[source]},
                  landmarks=np.arange(68) % len(vertices), weld=source)
    write_face_rig(rig, tmp_path / "rig")
    obj = read_obj(tmp_path / "rig" / "neutral.obj")
    assert len(obj.vertices) == len(vertices)  # one vertex per geometric vertex in the file, a UV per corner
    np.testing.assert_allclose(obj.corner_uvs, corner_uvs, atol=1e-7)
    back = load_face_rig(tmp_path / "rig")
    np.testing.assert_array_equal(back.faces, rig.faces)
    np.testing.assert_array_equal(back.weld, rig.weld)
    np.testing.assert_allclose(back.vertices, rig.vertices, atol=1e-7)
    np.testing.assert_allclose(back.uvs, rig.uvs, atol=1e-7)
    np.testing.assert_allclose(back.targets["lift"], rig.targets["lift"], atol=2e-7)


def test_normals_and_adjacency_cross_the_seam_through_the_weld():
    vertices, faces, corner_uvs = _band()
    source, split, _ = split_seams(faces, corner_uvs, len(vertices))
    world = vertices[source]
    # with the weld, a copy's normal is its vertex's on the unsplit band
    np.testing.assert_allclose(vertex_normals(world, split, source), vertex_normals(vertices, faces)[source], atol=1e-12)
    creased = vertex_normals(world, split)  # without the weld each side of the seam sees half its faces
    assert np.degrees(np.arccos(np.clip((creased[0] * creased[len(vertices)]).sum(), -1, 1))) > 45
    # the texture's smoothness pairs: 12 triangle pairs around the closed band, 11 when the seam cuts one
    assert len(adjacency(source[split])[0]) == 2 * COLUMNS
    assert len(adjacency(split)[0]) == 2 * COLUMNS - 1


def test_mediapipe_face_mesh_has_uv_indices_apart_from_vertex_indices_and_no_seam():
    """MediaPipe's canonical face: in every face the vt index differs from the v index, but each vertex has one UV
    (the dataset's README): no copies, and each vertex's UV is its own vt line, not the one of its number."""
    path = shared_dataset("mediapipe-canonical-face") / "canonical_face_model.obj"
    obj = read_obj(path)
    source, faces, uvs = split_seams(obj.faces, obj.corner_uvs, len(obj.vertices))
    assert len(source) == len(obj.vertices) == 468
    np.testing.assert_array_equal(faces, obj.faces)
    np.testing.assert_array_equal(uvs[faces], obj.corner_uvs)
    vt = np.array([ln.split()[1:3] for ln in path.read_text().splitlines() if ln.startswith("vt ")], float)
    assert (np.abs(uvs - vt).max(axis=1) > 1e-3).mean() > 0.9  # reading vt i as vertex i's UV would scramble them
