"""Triangle-mesh geometry shared by the renderer, the rig loaders and the stages that test visibility.

UV seams: a rig's OBJ gives UVs per face corner, and a vertex on a seam has one UV on each side. The renderer, the
texel map and glTF want one UV per vertex, so such a vertex is split (`split_seams`): one copy per distinct UV,
the copies appended after the original vertices. `weld` (N,) names, for every vertex, the smallest index at the same
geometric vertex (itself where there is no seam); topology that must cross a seam (vertex normals, the texture's
triangle adjacency and seam levelling) is taken on `weld[faces]`.
"""

from __future__ import annotations

import numpy as np


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face normals (F, 3), length twice the triangle's area, counter-clockwise faces pointing outward."""
    tri = np.take(vertices, faces, axis=0)  # np.take: a fifth of what fancy indexing costs on these gathers
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, weld: np.ndarray | None = None,
                   face_normal: np.ndarray | None = None) -> np.ndarray:
    """Unit vertex normals (N, 3): the area-weighted sum of the adjacent faces' normals (face_normal: those of
    face_normals, where the caller has them already); with `weld`, summed over every copy of a split vertex, so a
    UV seam leaves no crease in the shading."""
    fn = face_normals(vertices, faces) if face_normal is None else face_normal
    at = (faces if weld is None else weld[faces]).T.ravel()  # corner 0 of every face, then 1, then 2
    # bincount sums each vertex's faces in that order, as three np.add.at calls would (the same bits), 3 times faster
    normals = np.stack([np.bincount(at, np.tile(fn[:, i], 3), minlength=len(vertices)) for i in range(3)], axis=1)
    if weld is not None:
        normals = normals[weld]
    return normals / (np.linalg.norm(normals, axis=1, keepdims=True) + 1e-20)


def weld_of(source: np.ndarray) -> np.ndarray:
    """(N,) the smallest index i' with source[i'] == source[i], for each i: `source` names each vertex's geometric
    vertex in any numbering (xatlas's vertex map, a decimated mesh's kept ids)."""
    _, first, inverse = np.unique(np.asarray(source), return_index=True, return_inverse=True)
    return first[inverse.ravel()]


def geometric_vertices(weld: np.ndarray) -> np.ndarray:
    """(N,) bool: the vertices that are their own geometric vertex (not a copy split off at a UV seam)."""
    return weld == np.arange(len(weld))


def split_seams(faces: np.ndarray, corner_uvs: np.ndarray, n_vertices: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One vertex per distinct (vertex, UV) pair of the corners: (source (M,), faces (F, 3), uvs (M, 2)).

    faces (F, 3) index n_vertices vertices; corner_uvs (F, 3, 2) is each corner's UV. Vertex i < n_vertices keeps
    its index and the UV of its first corner in face order; every further UV of a vertex becomes a copy appended in
    the order the corners list it, source[copy] naming its vertex. So source is also the mesh's `weld`, ids below
    n_vertices (the landmarks) stay valid, and splitting a mesh written back welded gives the same numbering. A
    vertex no face uses keeps UV (0, 0).
    """
    faces = np.asarray(faces)
    corner_v = faces.ravel()
    keys = np.column_stack([corner_v.astype(np.float64), np.asarray(corner_uvs, np.float64).reshape(-1, 2)])
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(first, kind="stable")  # the distinct pairs in the order the corners list them
    pair_vertex = corner_v[first[order]]
    _, primary_pos = np.unique(pair_vertex, return_index=True)  # each vertex's first pair
    is_copy = np.ones(len(order), bool)
    is_copy[primary_pos] = False
    new_index = np.empty(len(order), np.int64)
    new_index[order[~is_copy]] = pair_vertex[~is_copy]
    new_index[order[is_copy]] = n_vertices + np.arange(int(is_copy.sum()))
    source = np.concatenate([np.arange(n_vertices), pair_vertex[is_copy]])
    uvs = np.zeros((len(source), 2))
    uvs[new_index] = keys[first, 1:]
    return source, new_index[inverse].reshape(faces.shape).astype(faces.dtype), uvs
