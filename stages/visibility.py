"""Which surface points of a posed mesh a camera sees: facing, not grazing, and not occluded.

The depth test runs against a z-buffer splatted from the mesh's vertices, projected through the
camera's full lens model, on a grid whose cell is 1.5 times the mesh's median projected edge length (at
least one pixel), so that neighbouring splats leave no holes. A point is occluded when
it lies behind the nearest surface of its cell by more than `tolerance_m` plus the depth its own
surface spans across one cell at its viewing angle. Shared by track (the photometric term's samples)
and texture (the triangles a camera may texture).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.camera import Camera


@dataclass
class View:
    """What one camera sees of a set of points: visible (P,) bool, cos of the viewing angle (P,), pixels (P, 2)."""

    visible: np.ndarray
    cos: np.ndarray
    px: np.ndarray


def depth_buffer(px: np.ndarray, depth: np.ndarray, width: int, height: int, cell: float) -> np.ndarray:
    """The nearest depth per cell of a (height / cell, width / cell) grid over the image; inf where nothing falls."""
    rows, cols = int(np.ceil(height / cell)), int(np.ceil(width / cell))
    c = np.floor(px / cell).astype(np.int64)
    inside = (c[:, 0] >= 0) & (c[:, 0] < cols) & (c[:, 1] >= 0) & (c[:, 1] < rows) & (depth > 0)
    buffer = np.full(rows * cols, np.inf)
    np.minimum.at(buffer, c[inside, 1] * cols + c[inside, 0], depth[inside])
    return buffer.reshape(rows, cols)


def camera_view(camera: Camera, vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                tolerance_m: float = 0.002, min_cos: float = 0.2, vertex_px: np.ndarray | None = None,
                points_px: np.ndarray | None = None) -> View:
    """Visibility of `points` (P, 3) with unit `normals` (P, 3) on the mesh (vertices (N, 3), faces (F, 3)), all
    in the world frame, from `camera`. min_cos: the grazing-angle cut-off (cosine between normal and view ray).
    vertex_px, points_px: the projections, where the caller has them already."""
    cam_vertices = vertices @ camera.R.T + camera.t
    vertex_px = camera.project(vertices) if vertex_px is None else vertex_px
    f = float(camera.K[0, 0])
    x, y = vertex_px[:, 0], vertex_px[:, 1]  # gathers per coordinate: 7 times faster than of (N, 2) rows
    dx, dy = np.take(x, faces[:, 0]) - np.take(x, faces[:, 1]), np.take(y, faces[:, 0]) - np.take(y, faces[:, 1])
    edges = np.sqrt(dx * dx + dy * dy)
    front = cam_vertices[faces[:, 0], 2] > 0
    cell = max(1.0, 1.5 * float(np.median(edges[front]))) if front.any() else 1.0
    buffer = depth_buffer(vertex_px, cam_vertices[:, 2], camera.width, camera.height, cell)

    depth = points @ camera.R[2] + camera.t[2]
    px = camera.project(points) if points_px is None else points_px
    to_camera = camera.centre - points
    distance = np.sqrt(to_camera[:, 0] ** 2 + to_camera[:, 1] ** 2 + to_camera[:, 2] ** 2)  # norm's sum, 4 times faster
    cos = np.einsum("ij,ij->i", normals, to_camera) / np.maximum(distance, 1e-12)
    in_image = (px[:, 0] >= 0) & (px[:, 0] <= camera.width - 1) & (px[:, 1] >= 0) & (px[:, 1] <= camera.height - 1)
    c = np.clip(np.floor(px / cell).astype(np.int64), 0, [buffer.shape[1] - 1, buffer.shape[0] - 1])
    nearest = np.take(buffer, c[:, 1] * buffer.shape[1] + c[:, 0])
    # the depth a surface tilted by the viewing angle spans across one cell
    slack = tolerance_m + cell * depth / f * np.sqrt(np.maximum(1 - cos**2, 0)) / np.maximum(cos, min_cos)
    visible = in_image & (depth > 0) & (cos >= min_cos) & (depth <= nearest + slack)
    return View(visible, cos, px)
