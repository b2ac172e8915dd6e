"""The actor's face rig: a neutral mesh with UVs and an albedo, expression targets, 68 landmark vertex ids.

`procedural_head()` builds the synthetic actor written in this project: an ellipsoid head sculpted
with Gaussian features (brow ridge, eye sockets, nose, cheeks, lips, chin), a mouth slit whose lower
lip can part from the upper one, and a mouth interior (cavity, upper and lower teeth, tongue) so that
opening the mouth changes the appearance as in a real capture. `load_face_rig()` reads a supplied face rig
(neutral OBJ + target OBJs + landmarks.json), such as ICT-FaceKit, split at its UV seams
(stages/mesh_geometry.py: a vertex with two UVs becomes two vertices, `FaceRig.weld` naming their geometric
vertex). ("Rig" alone, in calibration/, is the camera rig.)

The face frame (docs/conventions.md): metres, x to the actor's left (image right for a frontal camera),
y up, z out of the face.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import UserError
from stages.mesh_geometry import geometric_vertices, split_seams

# Controls of the procedural face rig; each is one expression target (a per-vertex displacement).
CONTROLS = (
    "jaw_open", "lip_round", "lip_press", "lip_stretch", "smile_left", "smile_right", "upper_lip_raise",
    "lower_lip_tuck", "lower_lip_down", "frown", "cheek_puff", "brow_inner_up", "brow_outer_up", "brow_down",
    "nose_wrinkle", "tongue_up",
)

PART_SKIN, PART_CAVITY, PART_UPPER_TEETH, PART_LOWER_TEETH, PART_TONGUE = range(5)

RADII = np.array([0.078, 0.115, 0.098])
MOUTH_Y = -0.037
MOUTH_HALF_WIDTH = 0.024
EYE_CENTRES = ((-0.032, 0.022), (0.032, 0.022))


@dataclass
class FaceRig:
    """A triangle mesh with per-vertex UVs (split at UV seams), expression targets as deltas, and 68 landmark ids."""

    vertices: np.ndarray  # (N, 3) float64, metres
    faces: np.ndarray  # (F, 3) int32, counter-clockwise seen from outside
    uvs: np.ndarray  # (N, 2) float64 in [0, 1], v up
    targets: dict[str, np.ndarray]  # name -> (N, 3) displacement at weight 1
    landmarks: np.ndarray  # (68,) int vertex ids, iBUG 300-W order
    albedo: np.ndarray | None = None  # (H, W, 3) uint8 RGB texture, row 0 = v 1
    parts: np.ndarray | None = None  # (N,) int part id
    name: str = "rig"
    meta: dict = field(default_factory=dict)
    eyes: EyePainter | None = None  # repaints painted eyes per frame (the procedural head; None: static albedo)
    weld: np.ndarray | None = None  # (N,) for a rig split at UV seams (stages/mesh_geometry.py); None: no seams

    def deformed(self, weights: dict[str, float] | np.ndarray) -> np.ndarray:
        """Neutral plus the weighted sum of targets (weights by name, or an array in `targets` order)."""
        names = list(self.targets)
        w = np.array([weights.get(n, 0.0) for n in names]) if isinstance(weights, dict) else np.asarray(weights)
        stack = np.stack([self.targets[n] for n in names])
        return self.vertices + np.tensordot(w, stack, axes=1)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _gauss(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-(((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _face_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Outward relief of the face over the ellipsoid, as a function of the frontal (x, y)."""
    h = 0.006 * _gauss(x, y, 0.0, 0.041, 0.045, 0.007)  # brow ridge
    for ex, ey in EYE_CENTRES:
        h -= 0.011 * _gauss(x, y, ex, ey, 0.017, 0.011)  # eye sockets
        h += 0.006 * _gauss(x, y, 2.2 * ex / 1.6, -0.008, 0.020, 0.018)  # cheekbones
    along = np.clip((0.030 - y) / 0.040, 0.0, 1.0)  # nose bridge to tip
    h += (0.004 + 0.020 * along**1.5) * _gauss(x, y, 0.0, 0.010, 0.006 + 0.005 * along, 0.022)
    h += 0.007 * _gauss(x, y, 0.0, -0.010, 0.009, 0.008)  # nose tip
    for side in (-1, 1):
        h += 0.008 * _gauss(x, y, side * 0.012, -0.016, 0.006, 0.005)  # nostril wings
    lip_profile = np.clip(1 - (x / MOUTH_HALF_WIDTH) ** 4, 0, 1)
    h += 0.006 * lip_profile * _gauss(x, y, 0.0, MOUTH_Y + 0.0065, 1.0, 0.0055)  # upper lip
    h += 0.0065 * lip_profile * _gauss(x, y, 0.0, MOUTH_Y - 0.007, 1.0, 0.006)  # lower lip
    h += 0.002 * _gauss(x, y, 0.0, -0.023, 0.006, 0.006)  # philtrum
    h += 0.007 * _gauss(x, y, 0.0, -0.072, 0.020, 0.013)  # chin
    return h


def _ellipsoid(theta: np.ndarray, phi: np.ndarray, centre: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.stack([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)], axis=-1)
    n = p / radii
    return centre + p * radii, n / np.linalg.norm(n, axis=-1, keepdims=True)


def _grid_faces(rows: int, cols: int, offset: int = 0, flip: bool = False) -> np.ndarray:
    """Two triangles per grid quad of a rows x cols vertex grid (rows bottom to top)."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = r * cols + c
    b, d, e = a + 1, a + cols, a + cols + 1
    tri = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)])
    return (tri[:, ::-1] if flip else tri) + offset


def _part_ellipsoid(centre, radii, rows, cols, uv_box, inward=False, top_only=False):
    phi = np.linspace(0.0 if top_only else -np.pi / 2, np.pi / 2, rows)
    theta = np.linspace(-np.pi, np.pi, cols)
    th, ph = np.meshgrid(theta, phi)
    pos, _ = _ellipsoid(th, ph, np.asarray(centre), np.asarray(radii))
    u0, v0, u1, v1 = uv_box
    uv = np.stack([u0 + (th + np.pi) / (2 * np.pi) * (u1 - u0), v0 + (ph - phi[0]) / (phi[-1] - phi[0]) * (v1 - v0)], -1)
    faces = _grid_faces(rows, cols, flip=inward)
    return pos.reshape(-1, 3), uv.reshape(-1, 2), faces


def _teeth_band(y_top, y_bottom, radius, z_centre, uv_box, cols=24):
    alpha = np.linspace(-0.95, 0.95, cols)
    ys = np.array([y_bottom, y_top])
    a, y = np.meshgrid(alpha, ys)
    pos = np.stack([radius * np.sin(a), y, z_centre + radius * np.cos(a)], -1)
    u0, v0, u1, v1 = uv_box
    uv = np.stack([u0 + (a + 0.95) / 1.9 * (u1 - u0), v0 + (y - y_bottom) / (y_top - y_bottom) * (v1 - v0)], -1)
    return pos.reshape(-1, 3), uv.reshape(-1, 2), _grid_faces(2, cols)


def _head_grid(cols: int, rows_below: int, rows_above: int):
    """Head vertices on an azimuth x elevation grid; one row lies exactly on the mouth line."""
    phi_mouth = np.arcsin(MOUTH_Y / RADII[1])
    phi = np.concatenate([np.linspace(np.radians(-78), phi_mouth, rows_below, endpoint=False),
                          np.linspace(phi_mouth, np.radians(87), rows_above)])
    # Denser columns towards the face (theta = 0): theta = pi * s * |s|^0.6 for uniform s.
    s = np.linspace(-1, 1, cols)
    theta = np.pi * s * np.abs(s) ** 0.6
    th, ph = np.meshgrid(theta, phi)
    base, normal = _ellipsoid(th, ph, np.zeros(3), RADII)
    x, y = base[..., 0], base[..., 1]
    narrow = 1 - 0.16 * _smoothstep(0.0, -0.10, y) * _smoothstep(0.0, 0.05, np.abs(x))
    front = _smoothstep(0.0, 0.05, base[..., 2])
    pos = base * np.stack([narrow, np.ones_like(narrow), np.ones_like(narrow)], -1)
    pos = pos + normal * (_face_height(x, y) * front)[..., None]
    uv = np.stack([(th + np.pi) / (2 * np.pi), 0.125 + 0.875 * (ph - phi[0]) / (phi[-1] - phi[0])], -1)
    return pos, uv, rows_below, base, phi


def procedural_head(cols: int = 140, rows_below: int = 44, rows_above: int = 56, texture_size: int = 1024,
                    seed: int = 0) -> FaceRig:
    pos, uv, mouth_row, base, phi = _head_grid(cols, rows_below, rows_above)
    rows = pos.shape[0]
    verts = pos.reshape(-1, 3)
    uvs = uv.reshape(-1, 2)
    faces = _grid_faces(rows, cols)
    # Split the mouth line: columns strictly inside the mouth get a lower-lip copy of their vertex.
    x_mouth = pos[mouth_row, :, 0]
    inside = np.nonzero((np.abs(x_mouth) < MOUTH_HALF_WIDTH) & (pos[mouth_row, :, 2] > 0))[0]
    inside = inside[1:-1]  # the extreme columns stay shared: they are the mouth corners
    upper_ids = mouth_row * cols + inside
    lower_ids = len(verts) + np.arange(len(inside))
    remap = np.arange(len(verts))
    remap[upper_ids] = lower_ids
    below_quads = np.arange(2 * (rows - 1) * (cols - 1)).reshape(2, rows - 1, cols - 1)[:, mouth_row - 1, :].ravel()
    faces[below_quads] = remap[faces[below_quads]]
    verts = np.concatenate([verts, verts[upper_ids]])
    uvs = np.concatenate([uvs, uvs[upper_ids]])
    parts = np.full(len(verts), PART_SKIN)
    lower_lip = np.zeros(len(verts), bool)
    lower_lip[lower_ids] = True
    upper_lip_line = np.zeros(len(verts), bool)
    upper_lip_line[upper_ids] = True

    pieces = [
        (PART_CAVITY, _part_ellipsoid((0, MOUTH_Y - 0.005, 0.048), (0.035, 0.022, 0.040), 14, 24, (0.02, 0.02, 0.23, 0.10),
                                      inward=True)),
        (PART_UPPER_TEETH, _teeth_band(MOUTH_Y + 0.008, MOUTH_Y - 0.003, 0.031, 0.057, (0.27, 0.02, 0.48, 0.10))),
        (PART_LOWER_TEETH, _teeth_band(MOUTH_Y - 0.0035, MOUTH_Y - 0.012, 0.029, 0.056, (0.27, 0.02, 0.48, 0.10))),
        (PART_TONGUE, _part_ellipsoid((0, MOUTH_Y - 0.017, 0.050), (0.017, 0.006, 0.024), 8, 20, (0.52, 0.02, 0.73, 0.10),
                                      top_only=True)),
    ]
    all_faces = [faces]
    for part, (p, u, f) in pieces:
        all_faces.append(f + len(verts))
        verts = np.concatenate([verts, p])
        uvs = np.concatenate([uvs, u])
        parts = np.concatenate([parts, np.full(len(p), part)])
    lower_lip = np.concatenate([lower_lip, np.zeros(len(verts) - len(lower_lip), bool)])
    upper_lip_line = np.concatenate([upper_lip_line, np.zeros(len(verts) - len(upper_lip_line), bool)])
    faces = np.concatenate(all_faces).astype(np.int32)
    mouth_line = np.zeros(len(verts), bool)
    mouth_line[mouth_row * cols:(mouth_row + 1) * cols] = True
    targets = _procedural_targets(verts, parts, lower_lip, mouth_line)
    # Landmarks are picked where the texture paints the features: on the undisplaced ellipsoid.
    painted = base.reshape(-1, 3)
    painted = np.concatenate([painted, painted[upper_ids], verts[len(painted) + len(upper_ids):]])
    landmarks = _procedural_landmarks(painted, parts, lower_lip, upper_lip_line, mouth_row, cols)
    albedo = paint_albedo(texture_size, phi, seed)
    return FaceRig(vertices=verts, faces=faces, uvs=uvs, targets=targets, landmarks=landmarks, albedo=albedo,
                   parts=parts, name="procedural-head", meta={"mouth_row": int(mouth_row), "cols": cols},
                   eyes=EyePainter(texture_size, phi, seed))


def _procedural_targets(v: np.ndarray, parts: np.ndarray, lower_lip: np.ndarray, mouth_line: np.ndarray) -> dict[str, np.ndarray]:
    """Displacements at weight 1; `lower_lip` marks the lower copies of the mouth line, `mouth_line` the originals."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    skin = parts == PART_SKIN
    front = _smoothstep(0.0, 0.05, z) * skin
    ax = np.abs(x)
    below = ((y < MOUTH_Y) & ~mouth_line) | lower_lip
    lateral = 1 - _smoothstep(0.6 * MOUTH_HALF_WIDTH, MOUTH_HALF_WIDTH + 0.022, ax)
    chin_level = _smoothstep(MOUTH_Y - 0.004, MOUTH_Y - 0.040, y) * (1 - _smoothstep(0.05, 0.078, ax))
    jaw_w = np.where(below, np.maximum(lateral, chin_level), 0.0) * _smoothstep(-0.03, 0.03, z)
    jaw_w = np.where(skin, jaw_w, 0.0)
    jaw_w[(parts == PART_LOWER_TEETH) | (parts == PART_TONGUE)] = 1.0
    cavity = parts == PART_CAVITY
    jaw_w[cavity] = _smoothstep(MOUTH_Y, MOUTH_Y - 0.015, y[cavity])

    def jaw_rotation(angle: float, weights: np.ndarray) -> np.ndarray:
        hinge = np.array([0.0, 0.005, -0.015])
        rel = v - hinge
        c, s = np.cos(angle), np.sin(angle)
        rotated = np.stack([rel[:, 0], rel[:, 1] * c - rel[:, 2] * s, rel[:, 1] * s + rel[:, 2] * c], -1)
        return (rotated - rel) * weights[:, None]

    mouth = _gauss(x, y, 0.0, MOUTH_Y, 0.034, 0.022) * front
    lips = _gauss(x, y, 0.0, MOUTH_Y, 0.028, 0.012) * front
    upper_lip = lips * (((y > MOUTH_Y) & ~lower_lip) | mouth_line)
    lower_lip_region = lips * below
    zero = np.zeros_like(v)

    def delta(dx=0.0, dy=0.0, dz=0.0) -> np.ndarray:
        return np.stack([np.broadcast_to(dx, x.shape), np.broadcast_to(dy, x.shape),
                         np.broadcast_to(dz, x.shape)], -1).astype(float)

    t: dict[str, np.ndarray] = {}
    t["jaw_open"] = jaw_rotation(np.radians(13.0), jaw_w)
    t["lip_round"] = delta(-0.45 * x * mouth, 0.0, 0.011 * mouth) + jaw_rotation(np.radians(2.0), jaw_w)
    t["lip_press"] = delta(0.0, -0.0015 * upper_lip + 0.0015 * lower_lip_region, -0.004 * lips)
    t["lip_stretch"] = delta(0.33 * x * mouth, 0.0, -0.002 * mouth)
    for name, side in (("smile_left", 1.0), ("smile_right", -1.0)):
        corner = _gauss(x, y, side * MOUTH_HALF_WIDTH, MOUTH_Y, 0.016, 0.016) * front
        cheek = _gauss(x, y, side * 0.036, -0.008, 0.018, 0.016) * front
        t[name] = delta(side * 0.007 * corner, 0.008 * corner + 0.003 * cheek, -0.003 * corner + 0.003 * cheek)
    raise_w = upper_lip * (1 - _smoothstep(0.5 * MOUTH_HALF_WIDTH, MOUTH_HALF_WIDTH, ax))
    t["upper_lip_raise"] = delta(0.0, 0.0055 * raise_w, 0.001 * raise_w)
    tuck_w = lower_lip_region * (1 - _smoothstep(0.6 * MOUTH_HALF_WIDTH, 1.1 * MOUTH_HALF_WIDTH, ax))
    t["lower_lip_tuck"] = delta(0.0, 0.003 * tuck_w, -0.009 * tuck_w)
    t["lower_lip_down"] = delta(0.0, -0.0055 * tuck_w, 0.001 * tuck_w)
    corners = (_gauss(x, y, MOUTH_HALF_WIDTH, MOUTH_Y, 0.016, 0.018)
               + _gauss(x, y, -MOUTH_HALF_WIDTH, MOUTH_Y, 0.016, 0.018)) * front
    chin = _gauss(x, y, 0.0, -0.065, 0.02, 0.012) * front
    t["frown"] = delta(0.0, -0.007 * corners + 0.002 * chin, 0.0)
    puff = (_gauss(np.abs(x), y, 0.037, -0.030, 0.020, 0.020)) * front
    normal_xz = np.stack([x / RADII[0] ** 2, np.zeros_like(x), z / RADII[2] ** 2], -1)
    normal_xz /= np.linalg.norm(normal_xz, axis=1, keepdims=True) + 1e-12
    t["cheek_puff"] = normal_xz * (0.011 * puff)[:, None] + delta(0.0, 0.0, -0.002 * lips)
    brow = lambda cx, sx: (_gauss(np.abs(x), y, cx, 0.041, sx, 0.010)) * front  # noqa: E731
    t["brow_inner_up"] = delta(0.0, 0.006 * brow(0.014, 0.012), 0.0)
    t["brow_outer_up"] = delta(0.0, 0.006 * brow(0.046, 0.014), 0.0)
    b = brow(0.030, 0.024)
    t["brow_down"] = delta(-np.sign(x) * 0.002 * b, -0.0045 * b, 0.001 * b)
    wings = _gauss(np.abs(x), y, 0.012, -0.012, 0.010, 0.010) * front
    t["nose_wrinkle"] = delta(0.0, 0.003 * wings + 0.002 * raise_w, 0.0)
    tongue = parts == PART_TONGUE
    t["tongue_up"] = zero.copy()
    t["tongue_up"][tongue, 1] = 0.010 * _smoothstep(0.045, 0.080, z[tongue])
    return t


def _nearest(v: np.ndarray, mask: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Ids of the masked vertices nearest (in frontal x, y) to each point."""
    ids = np.nonzero(mask)[0]
    d = np.linalg.norm(v[ids, None, :2] - points[None, :, :], axis=2)
    return ids[np.argmin(d, axis=0)]


def _procedural_landmarks(v, parts, lower_lip, upper_line, mouth_row, cols) -> np.ndarray:
    front_skin = (parts == PART_SKIN) & (v[:, 2] > 0.02) & ~lower_lip & ~upper_line
    a = np.pi * np.arange(17) / 16
    jaw = np.stack([-0.070 * np.cos(a), 0.010 - 0.088 * np.sin(a) ** 1.2], -1)
    brow_x = np.array([-0.052, -0.042, -0.032, -0.022, -0.013])
    brows_r = np.stack([brow_x, 0.038 + 0.006 * (1 - ((brow_x + 0.032) / 0.022) ** 2)], -1)
    brows_l = brows_r[::-1] * [-1, 1]
    nose = np.array([[0, 0.028], [0, 0.015], [0, 0.002], [0, -0.010],
                     [-0.011, -0.019], [-0.0055, -0.021], [0, -0.022], [0.0055, -0.021], [0.011, -0.019]])

    # Both eyes run clockwise in the image from their leftmost corner (iBUG 36-41, 42-47).
    lid_angles = np.radians([180, 120, 60, 0, -60, -120])
    eyes = [np.stack([cx + 0.013 * np.cos(lid_angles), cy + 0.006 * np.sin(lid_angles)], -1) for cx, cy in EYE_CENTRES]
    w = MOUTH_HALF_WIDTH
    outer = np.array([[-w, MOUTH_Y], [-0.015, MOUTH_Y + 0.007], [-0.006, MOUTH_Y + 0.0095], [0, MOUTH_Y + 0.008],
                      [0.006, MOUTH_Y + 0.0095], [0.015, MOUTH_Y + 0.007], [w, MOUTH_Y],
                      [0.015, MOUTH_Y - 0.009], [0.007, MOUTH_Y - 0.012], [0, MOUTH_Y - 0.0125],
                      [-0.007, MOUTH_Y - 0.012], [-0.015, MOUTH_Y - 0.009]])
    ids = np.concatenate([
        _nearest(v, front_skin, jaw), _nearest(v, front_skin, brows_r), _nearest(v, front_skin, brows_l),
        _nearest(v, front_skin, nose), _nearest(v, front_skin, eyes[0]), _nearest(v, front_skin, eyes[1]),
        _nearest(v, front_skin, outer),
    ])
    row = np.zeros(len(v), bool)
    row[mouth_row * cols:(mouth_row + 1) * cols] = True
    corner_r = _nearest(v, row & ~upper_line & ~lower_lip & (v[:, 2] > 0), np.array([[-w, MOUTH_Y]]))
    corner_l = _nearest(v, row & ~upper_line & ~lower_lip & (v[:, 2] > 0), np.array([[w, MOUTH_Y]]))
    inner_upper = _nearest(v, upper_line, np.array([[-0.010, MOUTH_Y], [0, MOUTH_Y], [0.010, MOUTH_Y]]))
    inner_lower = _nearest(v, lower_lip, np.array([[0.010, MOUTH_Y], [0, MOUTH_Y], [-0.010, MOUTH_Y]]))
    ids[48], ids[54] = corner_r[0], corner_l[0]
    inner = np.concatenate([corner_r, inner_upper, corner_l, inner_lower])
    return np.concatenate([ids, inner]).astype(np.int64)


def _albedo_coordinates(size: int, phi: np.ndarray, rows: slice = slice(None), cols: slice = slice(None)):
    """The undisplaced ellipsoid point (x, y, z) painted at each texel of the albedo (rows, cols), and u, v."""
    u, v = np.meshgrid((np.arange(size)[cols] + 0.5) / size, 1 - (np.arange(size)[rows] + 0.5) / size)
    th = u * 2 * np.pi - np.pi  # the head's u is linear in azimuth
    ph = phi[0] + (v - 0.125) / 0.875 * (phi[-1] - phi[0])
    base, _ = _ellipsoid(th, ph, np.zeros(3), RADII)
    return base[..., 0], base[..., 1], base[..., 2], u, v, th


EYE_HALF_AXES = (0.013, 0.006)  # the eye opening's half width and height (m)


def _paint_eyes(img: np.ndarray, x: np.ndarray, y: np.ndarray, front: np.ndarray, closure: float,
                gaze: tuple[float, float]) -> None:
    """Eye whites, iris and pupil (shifted by gaze), the lid line and, as closure grows, the upper lid
    coming down over the opening (closure 1: shut). img is float RGB, changed in place."""
    ax, ay = EYE_HALF_AXES
    for cx, cy in EYE_CENTRES:
        r = ((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2
        opening = front & (r < 1.0)
        lid = front & (r < 1.35) & (r >= 1.0)
        skin = img[opening].copy()
        img[opening] = [0.93, 0.91, 0.89]
        img[lid] = [0.30, 0.18, 0.15]
        gx, gy = cx + gaze[0], cy + gaze[1]
        iris_r2 = (x - gx) ** 2 + (y - gy) ** 2
        img[opening & (iris_r2 < 0.0055**2)] = [0.33, 0.22, 0.13]
        img[opening & (iris_r2 < 0.0024**2)] = [0.03, 0.03, 0.03]
        upper_shadow = front & (r >= 1.35) & (r < 3.0) & (y > cy)
        img[upper_shadow] *= 0.85
        if closure > 0:
            # the lid's edge sits at height 1 - 2 closure of the opening (1: the top, -1: the bottom)
            edge = 1 - 2 * closure
            yn = (y - cy) / ay
            covered = opening & (yn > edge)
            img[covered] = (skin * 0.82)[covered[opening]]
            img[opening & (yn > edge - 0.3) & (yn <= edge + 0.05)] = [0.22, 0.13, 0.10]  # the lashes


def paint_albedo(size: int, phi: np.ndarray, seed: int) -> np.ndarray:
    """The actor's skin, hair, brows, eyes (open, looking ahead), lips and the mouth interior, painted in UV space."""
    img, x, y, front = _paint_skin(size, phi, seed)
    _paint_eyes(img, x, y, front, 0.0, (0.0, 0.0))
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


class EyePainter:
    """Repaints the eye region of the procedural head's albedo for a lid closure and a gaze, frame by frame."""

    def __init__(self, size: int, phi: np.ndarray, seed: int):
        img, x, y, front = _paint_skin(size, phi, seed)
        ax, ay = EYE_HALF_AXES
        near = np.zeros_like(front)
        for cx, cy in EYE_CENTRES:
            near |= front & (((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2 < 3.2)
        rows, cols = np.nonzero(near)
        self.rows = slice(rows.min(), rows.max() + 1)
        self.cols = slice(cols.min(), cols.max() + 1)
        self.skin = img[self.rows, self.cols]
        self.x, self.y, self.front = x[self.rows, self.cols], y[self.rows, self.cols], front[self.rows, self.cols]

    def paint(self, albedo: np.ndarray, closure: float, gaze: tuple[float, float]) -> None:
        """Paint the eyes into albedo (uint8 RGB, the procedural head's), in place."""
        crop = self.skin.copy()
        _paint_eyes(crop, self.x, self.y, self.front, closure, gaze)
        albedo[self.rows, self.cols] = (np.clip(crop, 0, 1) * 255 + 0.5).astype(np.uint8)


def _paint_skin(size: int, phi: np.ndarray, seed: int):
    """Everything but the eyes: float RGB (size, size, 3), and the painted point's x, y and front mask."""
    rng = np.random.default_rng(seed)
    x, y, z, u, v, th = _albedo_coordinates(size, phi)
    front = z > 0
    img = np.empty((size, size, 3))
    noise = _smooth_noise(rng, size, 24) * 0.05 + _smooth_noise(rng, size, 96) * 0.025
    skin = np.array([0.80, 0.60, 0.50])
    img[:] = skin * (1 + noise[..., None])
    img += np.array([0.06, -0.02, -0.02]) * (_gauss(np.abs(x), y, 0.040, -0.012, 0.018, 0.015) * front)[..., None]
    hair = (y > 0.068 - 0.04 * np.clip(-z / RADII[2], 0, 1) + 0.01 * np.cos(6 * th)) | ((z < -0.03) & (y > -0.05))
    img[hair] = np.array([0.16, 0.11, 0.08]) * (1 + noise[hair, None] * 2)
    for sign in (-1, 1):
        bx = x * sign
        arc = 0.038 + 0.006 * (1 - ((bx - 0.032) / 0.022) ** 2)
        brow = front & (np.abs(bx - 0.032) < 0.021) & (np.abs(y - arc) < 0.0032 * (1 - 0.5 * ((bx - 0.032) / 0.021) ** 2))
        img[brow] = [0.20, 0.13, 0.09]
    for sign in (-1, 1):
        nostril = front & ((((x - sign * 0.0065) / 0.0035) ** 2 + ((y + 0.0205) / 0.0018) ** 2) < 1)
        img[nostril] = [0.25, 0.12, 0.10]
    lip_half = MOUTH_HALF_WIDTH * np.sqrt(np.clip(1 - ((y - MOUTH_Y) / 0.0135) ** 2, 0, 1))
    upper = (y >= MOUTH_Y) & (y < MOUTH_Y + 0.0095 - 0.004 * (np.abs(x) / MOUTH_HALF_WIDTH) ** 2)
    lower = (y < MOUTH_Y) & (y > MOUTH_Y - 0.0125 + 0.006 * (np.abs(x) / MOUTH_HALF_WIDTH) ** 2)
    lips = front & (np.abs(x) < lip_half) & (upper | lower)
    img[lips] = np.array([0.68, 0.30, 0.31]) * (1 + noise[lips, None])
    img[front & (np.abs(y - MOUTH_Y) < 0.0009) & (np.abs(x) < MOUTH_HALF_WIDTH)] = [0.35, 0.14, 0.14]
    # The interior strip (v < 0.125): cavity, teeth, tongue.
    strip = v < 0.125
    img[strip & (u < 0.25)] = [0.16, 0.04, 0.05]
    img[strip & (u >= 0.25) & (u < 0.5)] = [0.92, 0.90, 0.82]
    img[strip & (u >= 0.5) & (u < 0.75)] = [0.70, 0.28, 0.30]
    img[strip & (u >= 0.75)] = skin
    return img, x, y, front


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    import cv2

    coarse = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)


# --- face rig files: OBJ meshes, landmarks.json, albedo.png ---

def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray | None = None,
              weld: np.ndarray | None = None) -> None:
    """An OBJ of the mesh; with `weld` (a mesh split at UV seams) the copies are written as one vertex with a UV per
    corner, as the rig came, and read_obj + split_seams give this numbering back."""
    faces = np.asarray(faces)
    v_faces = faces if weld is None else weld[faces]
    kept = len(vertices) if weld is None else int(geometric_vertices(weld).sum())  # the originals come first
    text = "# facestudio rig mesh, metres\n" + _rows("v %.7f %.7f %.7f\n", vertices[:kept])
    if uvs is not None:
        text += _rows("vt %.7f %.7f\n", uvs)
        corners = np.stack([v_faces + 1, faces + 1], axis=2).reshape(len(faces), 6)  # v/vt of each corner
        text += _rows("f %d/%d %d/%d %d/%d\n", corners)
    else:
        text += _rows("f %d %d %d\n", v_faces + 1)
    path.write_text(text)


def _rows(line: str, values: np.ndarray) -> str:
    """Every row of values (n, k) through a printf-style line of k fields, in one formatting call (a Python loop
    over the rows took 3 s of each synthetic capture's 17 rig files)."""
    values = np.asarray(values)
    return (line * len(values)) % tuple(values.ravel().tolist())


def write_face_rig(rig: FaceRig, folder: Path) -> None:
    """The face rig folder a studio hands over: neutral.obj, targets/<name>.obj, landmarks.json, albedo.png."""
    import cv2

    from stages.image_io import write_image

    (folder / "targets").mkdir(parents=True, exist_ok=True)
    write_obj(folder / "neutral.obj", rig.vertices, rig.faces, rig.uvs, rig.weld)
    for name, delta in rig.targets.items():
        write_obj(folder / "targets" / f"{name}.obj", rig.vertices + delta, rig.faces, weld=rig.weld)
    meta = {"landmarks": rig.landmarks.tolist(), "units": "m", "name": rig.name}
    if rig.parts is not None:
        meta["parts"] = rig.parts.tolist()
    (folder / "landmarks.json").write_text(json.dumps(meta))
    if rig.albedo is not None:
        write_image(str(folder / "albedo.png"), cv2.cvtColor(rig.albedo, cv2.COLOR_RGB2BGR))


@dataclass
class ObjMesh:
    vertices: np.ndarray
    faces: np.ndarray
    corner_uvs: np.ndarray | None  # (F, 3, 2): a UV per face corner, as OBJ gives them
    topology: str  # digest of the face lines: equal topology, equal digest


def read_obj(path: Path, faces_needed: bool = True) -> ObjMesh:
    """Vertices, triangles (polygons fanned) and per-corner UVs (None when absent) of an OBJ file."""
    import hashlib

    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise UserError(f"{path}: cannot read mesh ({exc})") from None
    lines = text.splitlines()
    v_lines = [ln[2:] for ln in lines if ln.startswith("v ")]
    f_lines = [ln[2:] for ln in lines if ln.startswith("f ")]
    if not v_lines or not f_lines:
        raise UserError(f"{path}: no vertices or faces: not a mesh")
    try:
        v = np.array([ln.split()[:3] for ln in v_lines], dtype=np.float64)
    except ValueError:
        raise UserError(f"{path}: a vertex line does not hold three numbers") from None
    # Topology is the vertex indices of the faces: texture and normal indices are stripped.
    topology = hashlib.sha256(re.sub(r"/\S*", "", "\n".join(f_lines)).encode()).hexdigest()
    if not faces_needed:
        return ObjMesh(v, np.zeros((0, 3), np.int32), None, topology)
    faces, face_tex = [], []
    for ln in f_lines:
        corners = [c.split("/") for c in ln.split()]
        idx = [int(c[0]) for c in corners]
        tix = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
        for k in range(1, len(idx) - 1):
            faces.append((idx[0], idx[k], idx[k + 1]))
            face_tex.append((tix[0], tix[k], tix[k + 1]))
    f = np.array(faces, dtype=np.int64)
    f = np.where(f < 0, f + len(v) + 1, f) - 1
    if f.min() < 0 or f.max() >= len(v):
        raise UserError(f"{path}: a face refers to a vertex that does not exist")
    corner_uvs = None
    t_lines = [ln[3:] for ln in lines if ln.startswith("vt ")]
    ft = np.array(face_tex, dtype=np.int64) - 1
    if t_lines and (ft >= 0).all():
        if ft.max() >= len(t_lines):
            raise UserError(f"{path}: a face refers to a texture coordinate (vt) that does not exist")
        try:
            t = np.array([ln.split()[:2] for ln in t_lines], dtype=np.float64)
        except ValueError:
            raise UserError(f"{path}: a vt line does not hold two numbers") from None
        corner_uvs = t[ft]
    return ObjMesh(v, f.astype(np.int32), corner_uvs, topology)


def load_face_rig(folder: Path, neutral: str = "neutral.obj", targets: str = "targets/*.obj",
                  landmarks: list[int] | None = None, scale: float = 1.0, exclude: tuple[str, ...] = ()) -> FaceRig:
    """A supplied face rig: a neutral OBJ, target OBJs (absolute positions, same topology) and 68 landmark ids.

    Landmark ids come from `landmarks` or from the folder's landmarks.json; `scale` converts to metres.
    """
    meta_path = folder / "landmarks.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    if landmarks is None:
        if "landmarks" not in meta:
            raise UserError(f"{meta_path}: missing: the rig needs the 68 landmark vertex ids")
        landmarks = meta["landmarks"]
    neutral_path = folder / neutral
    if not neutral_path.exists():
        raise UserError(f"{neutral_path}: the rig's neutral mesh is missing")
    base = read_obj(neutral_path)
    v, faces = base.vertices, base.faces
    if not np.isfinite(v).all():
        raise UserError(f"{neutral_path}: NaN or infinite vertex coordinates")
    deltas = {}
    for path in sorted(folder.glob(targets)):
        if path == neutral_path or path.stem in exclude:
            continue
        target = read_obj(path, faces_needed=False)
        if target.vertices.shape != v.shape or target.topology != base.topology:
            raise UserError(f"{path}: topology differs from {neutral_path.name} "
                            f"({len(target.vertices)} vertices vs {len(v)}, or other faces)")
        if not np.isfinite(target.vertices).all():
            raise UserError(f"{path}: NaN or infinite vertex coordinates")
        deltas[path.stem] = (target.vertices - v) * scale
    if not deltas:
        raise UserError(f"{folder / targets}: no expression targets")
    ids = np.asarray(landmarks, dtype=np.int64)
    where = meta_path if meta else folder
    if ids.shape != (68,):
        raise UserError(f"{where}: the rig must list 68 landmark vertex ids, found {ids.size}")
    bad = ids[(ids < 0) | (ids >= len(v))]
    if bad.size:
        raise UserError(f"{where}: landmark id {int(bad[0])} is out of range (the mesh has {len(v)} vertices)")
    albedo = None
    if (folder / "albedo.png").exists():
        import cv2

        albedo = cv2.cvtColor(cv2.imread(str(folder / "albedo.png")), cv2.COLOR_BGR2RGB)
    parts = np.asarray(meta["parts"]) if "parts" in meta else None
    uvs, weld = None, None
    if base.corner_uvs is not None:
        source, faces, uvs = split_seams(faces, base.corner_uvs, len(v))
        if len(source) > len(v):
            v, deltas, weld = v[source], {k: d[source] for k, d in deltas.items()}, source
            parts = parts[source] if parts is not None else None
    return FaceRig(vertices=v * scale, faces=faces, uvs=uvs, targets=deltas, landmarks=ids, albedo=albedo,
                   parts=parts, name=meta.get("name", folder.name), meta={"units_scale": scale}, weld=weld)
