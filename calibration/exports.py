"""Calibrated rigs in the project's schema (cameras.json) and in OpenCV YAML, COLMAP text and mrcal
.cameramodel, each with a reader so that every export round-trips (same projections). Conventions:
docs/conventions.md; each format's own (COLMAP's pixel centres, mrcal's rt order) is converted here."""

from __future__ import annotations

import ast
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .camera import Camera
from .errors import CalibrationError
from .poses import R_from_axis_angle

# mrcal's lens models that are OpenCV's (the coefficients in OpenCV's order), and their coefficient counts;
# mrcal has no tilted-sensor model (OpenCV's 14)
OPENCV_LENSMODELS = {"LENSMODEL_PINHOLE": 0, "LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5, "LENSMODEL_OPENCV8": 8,
                     "LENSMODEL_OPENCV12": 12}


def mrcal_lensmodel(coefficients: int) -> str:
    """The model mrcal solves for the calibrate param `coefficients` (3 is 4 with k2 free; 14 is cut to 12):
    a model with more terms than the solve leaves a coefficient unobservable and mrcal's uncertainty singular."""
    if coefficients <= 4:
        return "LENSMODEL_OPENCV4"
    return "LENSMODEL_OPENCV5" if coefficients <= 5 else ("LENSMODEL_OPENCV8" if coefficients <= 8 else "LENSMODEL_OPENCV12")


def write_cameras_json(path: Path, cameras: list[Camera], extra: dict | None = None) -> None:
    path.write_text(json.dumps({"units": "m", "convention": "opencv, world-to-camera R t, pixel centres at integers",
                                "cameras": [c.to_json() for c in cameras], **(extra or {})}, indent=1))


def read_cameras_json(path: Path, order: Sequence[str] | None = None) -> list[Camera]:
    """The cameras of a cameras.json; with `order` (camera ids), those cameras in that order."""
    cameras = [Camera.from_json(c) for c in json.loads(path.read_text())["cameras"]]
    if order is None:
        return cameras
    by_id = {c.id: c for c in cameras}
    missing = [c for c in order if c not in by_id]
    if missing:
        raise CalibrationError(f"{path}: no camera {', '.join(missing)}: calibrate the recording's cameras again")
    return [by_id[c] for c in order]


def write_opencv_yaml(path: Path, cameras: list[Camera]) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_ids", "\n".join(c.id for c in cameras))
    for c in cameras:
        fs.startWriteStruct(c.id, cv2.FileNode_MAP)
        fs.write("image_width", c.width)
        fs.write("image_height", c.height)
        fs.write("camera_matrix", c.K)
        fs.write("distortion_coefficients", c.dist.reshape(1, -1))
        fs.write("R", c.R)
        fs.write("t", c.t.reshape(3, 1))
        fs.endWriteStruct()
    fs.release()


def read_opencv_yaml(path: Path) -> list[Camera]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    ids = fs.getNode("camera_ids").string().split("\n")
    out = []
    for cid in ids:
        n = fs.getNode(cid)
        out.append(Camera(cid, int(n.getNode("image_width").real()), int(n.getNode("image_height").real()),
                          n.getNode("camera_matrix").mat(), n.getNode("distortion_coefficients").mat().ravel(),
                          n.getNode("R").mat(), n.getNode("t").mat().ravel()))
    fs.release()
    return out


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Hamilton quaternion (w, x, y, z) of a rotation matrix."""
    w = np.sqrt(max(0.0, 1 + np.trace(R))) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# COLMAP's FULL_OPENCV: fx fy cx cy and OpenCV's first 8 coefficients; the terms after them it cannot hold
COLMAP_COEFFICIENTS = 8
BEYOND_COLMAP = ("s1", "s2", "s3", "s4", "tau_x", "tau_y")  # OpenCV's coefficients 8-13: thin prism, sensor tilt


def colmap_refusal(cameras: list[Camera]) -> str | None:
    """Why COLMAP's FULL_OPENCV cannot hold these cameras (each camera named, with its non-zero terms beyond the
    8 coefficients), or None where it holds every one exactly."""
    held = []
    for c in cameras:
        extra = [BEYOND_COLMAP[k] for k in np.flatnonzero(c.dist[COLMAP_COEFFICIENTS:])]
        if extra:
            held.append(f"camera {c.id}'s {c.model} ({' '.join(extra)} non-zero)")
    if not held:
        return None
    return (f"COLMAP's FULL_OPENCV has {COLMAP_COEFFICIENTS} coefficients (k1 k2 p1 p2 k3 k4 k5 k6), no thin-prism "
            f"or tilt terms: it cannot hold {', '.join(held)}")


def write_colmap(folder: Path, cameras: list[Camera]) -> None:
    """A COLMAP sparse model (text): FULL_OPENCV cameras, one image per camera, no points.

    COLMAP's pixel convention puts pixel centres at +0.5, so principal points shift by 0.5. Cameras with
    non-zero thin-prism or tilt terms are refused before anything is written (dropping them would give a
    model that projects differently); 12 or 14 coefficients whose extra terms are zero export exactly.
    """
    refusal = colmap_refusal(cameras)
    if refusal is not None:
        raise CalibrationError(f"{folder}: {refusal}")
    folder.mkdir(parents=True, exist_ok=True)
    cams = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    imgs = ["# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D"]
    for i, c in enumerate(cameras, start=1):
        d = np.zeros(COLMAP_COEFFICIENTS)
        d[:min(COLMAP_COEFFICIENTS, len(c.dist))] = c.dist[:COLMAP_COEFFICIENTS]  # the rest is zero (checked above)
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        params = [c.K[0, 0], c.K[1, 1], c.K[0, 2] + 0.5, c.K[1, 2] + 0.5, k1, k2, p1, p2, k3, k4, k5, k6]
        cams.append(f"{i} FULL_OPENCV {c.width} {c.height} " + " ".join(f"{v:.12g}" for v in params))
        q = _quaternion(c.R)
        imgs.append(f"{i} " + " ".join(f"{v:.12g}" for v in (*q, *c.t)) + f" {i} {c.id}.png")
        imgs.append("")
    (folder / "cameras.txt").write_text("\n".join(cams) + "\n")
    (folder / "images.txt").write_text("\n".join(imgs) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n")


def read_colmap(folder: Path) -> list[Camera]:
    cams = {}
    for line in (folder / "cameras.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        f = line.split()
        p = [float(v) for v in f[4:]]
        K = np.array([[p[0], 0, p[2] - 0.5], [0, p[1], p[3] - 0.5], [0, 0, 1]])
        cams[f[0]] = (int(f[2]), int(f[3]), K, np.array(p[4:]))
    out = []
    lines = [ln for ln in (folder / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    for line in lines[::2]:
        f = line.split()
        w, h, K, dist = cams[f[8]]
        out.append(Camera(Path(f[9]).stem, w, h, K, dist, _rotation(np.array(f[1:5], float)), np.array(f[5:8], float)))
    return out


def cameramodel_lensmodel(dist: np.ndarray) -> str | None:
    """mrcal's lens model that holds these OpenCV coefficients exactly, or None where it has none: 14
    coefficients fit LENSMODEL_OPENCV12 only with a zero sensor tilt (the last two)."""
    n = 12 if len(dist) == 14 and not np.any(dist[12:]) else len(dist)
    return next((model for model, count in OPENCV_LENSMODELS.items() if count == n), None)


def write_cameramodel(path: Path, camera: Camera) -> None:
    """mrcal's .cameramodel of the lens model that was solved: a Python literal; extrinsics are rt_cam_ref
    (rvec, t), world-to-camera."""
    lensmodel = cameramodel_lensmodel(camera.dist)
    if lensmodel is None:
        raise CalibrationError(f"{path}: mrcal has no lens model for camera {camera.id}'s {camera.model} (a tilted "
                               f"sensor): its OpenCV models are {', '.join(OPENCV_LENSMODELS)}")
    dist = camera.dist[:OPENCV_LENSMODELS[lensmodel]]
    intrinsics = [camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2], *dist]
    path.write_text("# generated by facestudio\n{\n"
                    f"    'lensmodel':  '{lensmodel}',\n"
                    f"    'intrinsics': [ {', '.join(f'{v:.15g}' for v in intrinsics)} ],\n"
                    f"    'extrinsics': [ {', '.join(f'{v:.15g}' for v in (*camera.rvec, *camera.t))} ],\n"
                    f"    'imagersize': [ {camera.width}, {camera.height} ],\n}}\n")


def read_cameramodel(path: Path, camera_id: str | None = None) -> Camera:
    """A .cameramodel of one of mrcal's OpenCV-compatible lens models; mrcal's own models (splined,
    CAHVOR, ...) are refused by name: the project's Camera projects with OpenCV's model only."""
    text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.lstrip().startswith("#"))
    d = ast.literal_eval(text)
    model = d.get("lensmodel", "")
    if model not in OPENCV_LENSMODELS or len(d["intrinsics"]) != 4 + OPENCV_LENSMODELS[model]:
        raise CalibrationError(f"{path}: lens model {model!r} with {len(d['intrinsics'])} intrinsics is not one of "
                               f"{', '.join(OPENCV_LENSMODELS)}; convert it with mrcal-convert-lensmodel --to LENSMODEL_OPENCV8")
    fx, fy, cx, cy, *dist = d["intrinsics"]
    ext = np.array(d.get("extrinsics", [0, 0, 0, 0, 0, 0]), float)
    w, h = d["imagersize"]
    return Camera(camera_id or path.stem, int(w), int(h), np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]),
                  np.array(dist, float), R_from_axis_angle(ext[:3]), ext[3:])
