"""Exports for game engines and DCC tools: per-frame parameters (JSON and CSV), a glTF 2.0 binary (.glb) with the
PCA basis as morph targets and the weights and head pose animated, the texture sequence, and a manifest.

The .glb is written directly (glTF 2.0: a JSON chunk and a BIN chunk, little-endian): the mesh in the face model's
frame (metres), UVs flipped to glTF's top-left origin, one morph target per PCA component (its displacement field),
the actor's texture as the base colour, and one animation: the node's morph weights (LINEAR, at the clip's
fps) and its translation and rotation (the head pose relative to the clip's neutral pose, so the head rests at the
origin). Readers: pygltflib, trimesh, Blender, three.js's GLTFLoader.
"""

from __future__ import annotations

import csv
import io
import json
import struct
from pathlib import Path

import numpy as np

from calibration.poses import R_from_axis_angle

FLOAT, UINT32 = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


def quaternion_xyzw(axis_angle: np.ndarray) -> np.ndarray:
    """(T, 3) axis-angle to (T, 4) unit quaternions, glTF's order (x, y, z, w)."""
    r = np.atleast_2d(np.asarray(axis_angle, np.float64))
    angle = np.linalg.norm(r, axis=1, keepdims=True)
    axis = np.divide(r, angle, out=np.zeros_like(r), where=angle > 0)
    return np.hstack([axis * np.sin(angle / 2), np.cos(angle / 2)])


def relative_poses(poses: np.ndarray, neutral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each pose6 T_world_face relative to the neutral one: T_neutral^-1 T_pose as (translation (T, 3), axis-angle (T, 3))."""
    import cv2

    Rn = R_from_axis_angle(np.asarray(neutral[3:6], float))
    tn = np.asarray(neutral[:3], float)
    trans, rots = [], []
    for p in np.asarray(poses, float):
        R = Rn.T @ R_from_axis_angle(p[3:6])
        trans.append(Rn.T @ (p[:3] - tn))
        rots.append(cv2.Rodrigues(R)[0].ravel())
    return np.asarray(trans), np.asarray(rots)


class _Bin:
    """The BIN chunk being built, with its bufferViews and accessors."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, payload: bytes, target: int | None = None) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": len(payload),
                           **({"target": target} if target else {})})
        self.data += payload
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int | None = None, bounds: bool = False) -> int:
        component = UINT32 if array.dtype.kind in "ui" else FLOAT
        data = np.ascontiguousarray(array, dtype=np.uint32 if component == UINT32 else np.float32)
        acc = {"bufferView": self.view(data.tobytes(), target), "componentType": component, "count": len(data), "type": kind}
        if bounds:
            flat = data.reshape(len(data), -1)
            acc["min"], acc["max"] = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(path: Path, x0: np.ndarray, basis: np.ndarray, faces: np.ndarray, uvs: np.ndarray, texture_png: bytes,
              weights: np.ndarray, poses: np.ndarray, neutral_pose: np.ndarray, fps: float,
              target_names: list[str] | None = None) -> None:
    """The face as a .glb: morph targets = the PCA basis (K, N, 3), animated by weights (T, K) and poses (T, 6)."""
    b = _Bin()
    position = b.accessor(x0.astype(np.float32), "VEC3", ARRAY_BUFFER, bounds=True)
    texcoord = b.accessor(np.column_stack([uvs[:, 0], 1 - uvs[:, 1]]).astype(np.float32), "VEC2", ARRAY_BUFFER)
    indices = b.accessor(faces.astype(np.uint32).ravel(), "SCALAR", ELEMENT_ARRAY_BUFFER)
    targets = [{"POSITION": b.accessor(basis[k].astype(np.float32), "VEC3", ARRAY_BUFFER, bounds=True)}
               for k in range(len(basis))]
    image_view = b.view(texture_png)
    times = b.accessor(np.arange(len(weights), dtype=np.float32) / fps, "SCALAR", bounds=True)
    weight_values = b.accessor(np.asarray(weights, np.float32).ravel(), "SCALAR")
    translation, rotation = relative_poses(poses, neutral_pose)
    trans_values = b.accessor(translation.astype(np.float32), "VEC3")
    rot_values = b.accessor(quaternion_xyzw(rotation).astype(np.float32), "VEC4")
    names = target_names or [f"pca{k:02d}" for k in range(len(basis))]
    doc = {
        "asset": {"version": "2.0", "generator": "facestudio"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "face", "mesh": 0}],
        "meshes": [{"name": "face", "primitives": [{"attributes": {"POSITION": position, "TEXCOORD_0": texcoord},
                                                     "indices": indices, "material": 0, "targets": targets}],
                    "weights": [0.0] * len(basis), "extras": {"targetNames": names}}],
        "materials": [{"name": "actor", "extensions": {"KHR_materials_unlit": {}},
                       "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1}}],
        "extensionsUsed": ["KHR_materials_unlit"],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9987}],
        "images": [{"bufferView": image_view, "mimeType": "image/png"}],
        "animations": [{"name": "clip", "samplers": [
            {"input": times, "output": weight_values, "interpolation": "LINEAR"},
            {"input": times, "output": trans_values, "interpolation": "LINEAR"},
            {"input": times, "output": rot_values, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}},
                         {"sampler": 1, "target": {"node": 0, "path": "translation"}},
                         {"sampler": 2, "target": {"node": 0, "path": "rotation"}}]}],
        "buffers": [{"byteLength": len(b.data)}],
        "bufferViews": b.views, "accessors": b.accessors,
    }
    payload = json.dumps(doc, separators=(",", ":")).encode()
    payload += b" " * (-len(payload) % 4)
    binary = bytes(b.data) + b"\0" * (-len(b.data) % 4)
    total = 12 + 8 + len(payload) + 8 + len(binary)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<I4s", len(payload), b"JSON") + payload)
        f.write(struct.pack("<I4s", len(binary), b"BIN\0") + binary)


def parameter_rows(labels: list[str], weights: np.ndarray, poses: np.ndarray, latents: np.ndarray,
                   fps: float) -> list[dict]:
    """One row per frame: frame, time, label, pose6 (tx ty tz rx ry rz), the K weights, the latent."""
    return [{"frame": k, "time_s": k / fps, "label": labels[k], "pose6": poses[k].tolist(), "weights": weights[k].tolist(),
             "latent": latents[k].tolist()} for k in range(len(weights))]


def write_parameters(folder: Path, rows: list[dict]) -> None:
    """parameters.json (the rows) and parameters.csv (pose and weights flattened; the latent only in the JSON)."""
    (folder / "parameters.json").write_text(json.dumps({"frames": rows}, indent=1))
    if not rows:
        return
    k = len(rows[0]["weights"])
    header = ["frame", "time_s", "label", "tx", "ty", "tz", "rx", "ry", "rz", *[f"b{i:02d}" for i in range(k)]]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for r in rows:
        writer.writerow([r["frame"], f"{r['time_s']:.6f}", r["label"], *[f"{v:.7g}" for v in r["pose6"]],
                         *[f"{v:.7g}" for v in r["weights"]]])
    (folder / "parameters.csv").write_text(buf.getvalue())
