"""What the texture stage looks at besides the solve: the held-out camera and its renderer, the eye texels
(blinks must show in the texture), and the stage's figures over the takes."""

from __future__ import annotations

import numpy as np

from calibration.camera import Camera
from calibration.poses import R_from_axis_angle
from pipeline.errors import UserError


def heldout_camera(cameras: list[Camera], track, name: str) -> int:
    """The camera left out of the held-out check: `name`, or for auto the one that looks most squarely at
    the face (the model's +z, out of the face, rotated by the take's median pose)."""
    ids = [c.id for c in cameras]
    if name != "auto":
        if name not in ids:
            raise UserError(f"texture param heldout_camera {name!r} is not a camera of this recording ({', '.join(ids)})")
        return ids.index(name)
    pose = np.nanmedian(track.pose[track.tracked], axis=0)
    facing = R_from_axis_angle(pose[3:6]) @ np.array([0.0, 0.0, 1.0])
    to_cameras = np.array([c.centre - pose[:3] for c in cameras])
    cos = to_cameras @ facing / np.linalg.norm(to_cameras, axis=1)
    return int(np.argmax(cos))


def eye_texels(model, size: int) -> np.ndarray | None:
    """Boolean (size, size) mask of the texels inside both eyes' landmark outlines (iBUG 36-41, 42-47), in UV."""
    import cv2

    mask = np.zeros((size, size), np.uint8)
    for eye in (range(36, 42), range(42, 48)):
        uv = model.uvs[model.landmarks[list(eye)]]
        pts = np.stack([uv[:, 0] * size - 0.5, (1 - uv[:, 1]) * size - 0.5], axis=1)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return mask.astype(bool) if mask.any() else None


class HeldoutRenderer:
    """The textured mesh, unlit (the texture carries the shading it was captured with), rendered into a
    camera through its lens model with the synthetic studio's renderer; and the mask of the textured part."""

    def __init__(self, faces: np.ndarray, uvs: np.ndarray, n_vertices: int, size: int):
        self.args = (faces, uvs, n_vertices, size)
        self.renderer = None

    def __call__(self, camera: Camera, world: np.ndarray, texture: np.ndarray, filled: np.ndarray):
        from stages.capture.render import Material, Renderer

        if self.renderer is None:  # a GL context only where the check runs
            faces, uvs, n_vertices, size = self.args
            self.renderer = Renderer(supersample=1, light_weights=(0.0, 0.0))
            self.mesh = self.renderer.mesh(faces, uvs, np.zeros((size, size, 3), np.uint8), Material(ambient=1.0, specular=0.0),
                                           n_vertices)
        self.mesh.update(world)
        self.mesh.set_texture((np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8))
        image = self.renderer.render(camera, [self.mesh], (0.0, 0.0, 0.0))
        self.mesh.set_texture(np.repeat(filled[..., None] * np.uint8(255), 3, axis=2))
        mask = self.renderer.render(camera, [self.mesh], (0.0, 0.0, 0.0))[..., 0] > 0.98
        return image, mask


def stage_metrics(summaries: dict[str, dict]) -> dict[str, float]:
    """The stage's figures from the takes' summaries (frame-weighted means where a take's figure is a mean)."""
    frames = np.array([s["frames"] for s in summaries.values()], float)

    def mean(key: str, source=lambda s, k: s[k]) -> float:
        values = np.array([np.nan if source(s, key) is None else source(s, key) for s in summaries.values()], float)
        ok = np.isfinite(values)
        return float((values[ok] * frames[ok]).sum() / frames[ok].sum()) if ok.any() else float("nan")

    energy = {k: float(sum(s["energy"][k] for s in summaries.values())) for k in ("data", "smoothness", "temporal", "total")}
    metrics = {"frames": int(frames.sum()), "energy": energy["total"], "energy_data": energy["data"],
               "energy_smoothness": energy["smoothness"], "energy_temporal": energy["temporal"],
               "label_change_frac": mean("label_change_frac", lambda s, k: s["energy"][k]),
               "seam_err_before": mean("seam_err_before"), "seam_err": mean("seam_err"),
               "unfilled_frac": mean("unfilled_frac"),
               "unseen_frac": float(sum(s["unseen"] for s in summaries.values())
                                    / max(sum(s["frames"] * s["triangles"] for s in summaries.values()), 1)),
               "truncated": int(sum(s["truncated"] for s in summaries.values())),
               "seconds": float(sum(s["wall_seconds"] for s in summaries.values())),
               "peak_mb": float(max(s["peak_rss_mb"] for s in summaries.values()))}
    evaluated = [s["evaluation"] for s in summaries.values() if s["evaluation"]]
    if evaluated:
        for method, key in (("expansion", "heldout_psnr_db"), ("argmin", "heldout_psnr_argmin_db"),
                            ("no_temporal", "heldout_psnr_no_temporal_db")):
            metrics[key] = float(np.mean([e[method] for e in evaluated]))
    closure = [(b, c) for s in summaries.values() if s["eye_closure"] is not None
               for b, c in zip(s["eye_brightness"], s["eye_closure"]) if b is not None]
    if closure:
        b, c = np.array(closure).T
        if c.std() > 0 and b.std() > 0:
            # shut lids cover the white: the eyes' texels darken as the truth closes them
            metrics["eye_closure_corr"] = float(np.corrcoef(b, c)[0, 1])
            metrics["eye_shut_vs_open"] = float(b[c >= 0.99].mean() / b[c == 0].mean()) if (c >= 0.99).any() else float("nan")
    return metrics
