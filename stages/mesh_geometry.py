"""Triangle-mesh geometry shared by the renderer and the stages that test visibility: vertex normals."""

from __future__ import annotations

import numpy as np


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face normals (F, 3), length twice the triangle's area, counter-clockwise faces pointing outward."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals (N, 3): the area-weighted sum of the adjacent faces' normals."""
    fn = face_normals(vertices, faces)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    return normals / (np.linalg.norm(normals, axis=1, keepdims=True) + 1e-20)
