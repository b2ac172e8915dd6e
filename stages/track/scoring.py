"""The track stage's figures against a synthetic recording's ground truth, per take and for the whole stage.

Ground truth lives in the studio's world, the tracked pose in calibrate's: both are compared in the
true world after the rigid alignment of the calibrated camera centres to the true ones
(calibration.rig.world_alignment). Vertices are scored over the face surface (the face rig's skin,
not the teeth and tongue inside the mouth); basis_floor is the error the 15-component basis cannot
avoid (the true deformation minus its projection onto B), the best any tracker could do.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from calibration.camera import Camera
from calibration.poses import T_from_pose6
from calibration.rig import world_alignment
from pipeline.context import ChunkResult, chunks_by_group
from stages.facemodel.model import FaceModel
from stages.facemodel.posing import deformed
from stages.ground_truth import GroundTruth
from stages.mesh_geometry import geometric_vertices

from .artifact import TakeTrack

HIDDEN_BELOW = 0.1  # a direction of the basis with less norm than this over the skin (1 over the mesh) is not shown


def _angle_deg(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


@lru_cache(maxsize=2)
def _face_rig(folder: Path):
    """The face rig the truth was rendered with, loaded once per process (some 1.2 s of OBJ parsing)."""
    from stages.capture.face_rig import load_face_rig

    return load_face_rig(folder) if (folder / "landmarks.json").is_file() else None


@dataclass(frozen=True)
class TakeTruth:
    """A take's frames as the truth has them, built once (take_truth) to score any number of tracks of them."""

    T_gt_cal: np.ndarray  # (4, 4): calibrate's world into the true one (the camera centres' alignment)
    T_true: np.ndarray  # (T, 4, 4): the head's true pose in the true world
    skin_world: np.ndarray | None  # (T, S, 3): the true mesh's skin in the true world; None without a rig of the model's
    skin: np.ndarray | None  # (N,) bool: the model's vertices scored (the face rig's skin)
    b_true: np.ndarray  # (T, K): the true deformation projected onto the basis (NaN without the rig)
    b_surface: np.ndarray  # (T, K): the weights an exact observer of the skin reaches (surface_observer)
    basis_floor_mm: np.ndarray  # (T,): what of the true deformation the basis cannot hold, RMS over the skin


def take_truth(gt: GroundTruth, rig_folder: Path, take: str, frames: np.ndarray, cameras: list[Camera],
               model: FaceModel) -> TakeTruth:
    """The truth of a take's frames for score_track: pose, the posed true mesh over the skin, b_true, the floor."""
    from stages.capture.face_rig import PART_SKIN

    truth = gt.take(take)
    face_rig = _face_rig(rig_folder)
    T_true = T_from_pose6(truth["pose"][frames])
    skin_world, skin = None, None
    b_true, floor = np.full((len(frames), len(model.basis)), np.nan), np.full(len(frames), np.nan)
    b_surface = b_true
    # the truth's weights are the performance's controls, by name (a face rig read from disk lists its targets
    # in file order); a supplied rig driven through blends of its own targets gets pose errors only
    controls = gt.labels(take)["controls"]
    if face_rig is not None and len(face_rig.vertices) == len(model.x0) and set(controls) <= set(face_rig.targets):
        skin = face_rig.parts == PART_SKIN if face_rig.parts is not None else np.ones(len(model.x0), bool)
        targets = np.stack([face_rig.targets[name] for name in controls])  # once: FaceRig.deformed stacks per call
        local = face_rig.vertices + np.tensordot(truth["weights"][frames], targets, axes=1)  # (T, N, 3)
        b_true, b_surface = model.project(local - model.x0), surface_observer(model, skin, local - model.x0)
        floor = np.sqrt(((deformed(model.x0, model.basis, b_true) - local)[:, skin] ** 2).sum(axis=2).mean(axis=1)) * 1000
        skin_world = _posed(T_true, local[:, skin])
    return TakeTruth(world_alignment(cameras, gt.cameras), T_true, skin_world, skin, b_true, b_surface, floor)


def surface_observer(model: FaceModel, skin: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """(T, K): the weights of an exact observer of the face surface, for deformations delta (T, N, 3) from x0: their
    least squares over the skin's vertices alone and, along the basis' directions that the skin does not show (whose
    norm over it is under HIDDEN_BELOW, of 1 over the whole mesh), the choice of the tracker's prior, the least sum of
    (b_j / s_j)^2. Against b_true it is the error that no tracker of the surface with that prior avoids (blend_floor), as
    basis_floor is the vertices': on the procedural head the tongue's direction, which carries some of components 0, 7
    and 8 (docs/stages/track.md, session 30)."""
    shown_vertices = np.zeros(len(model.x0), bool)
    shown_vertices[geometric_vertices(model.weld)] = True
    shown_vertices &= skin
    U, S, Vt = np.linalg.svd(model.basis[:, shown_vertices].reshape(len(model.basis), -1).T, full_matrices=False)
    shown = S >= HIDDEN_BELOW
    b = (delta[:, shown_vertices].reshape(len(delta), -1) @ U[:, shown] / S[shown]) @ Vt[shown]
    hidden = Vt[~shown]  # (H, K)
    if len(hidden):  # b + t hidden with the least prior: (hidden W hidden^T) t = -hidden W b, W = diag(1 / s^2)
        weighted = hidden / model.spread**2
        b = b + np.linalg.solve(weighted @ hidden.T, -weighted @ b.T).T @ hidden
    return b


def _posed(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each frame's points (T, S, 3) mapped by its transform (T, 4, 4)."""
    return points @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]


def score_track(truth: TakeTruth, model: FaceModel, track: TakeTrack) -> dict[str, np.ndarray]:
    """A track of a take's frames against their truth: rot_err_deg, trans_err_mm, vertex_rmse_mm, basis_floor_mm (T,),
    b_true and b_surface (T, K); NaN on untracked frames."""
    T_track = truth.T_gt_cal @ T_from_pose6(np.nan_to_num(track.pose))  # (T, 4, 4) in the true world
    dR = np.einsum("tji,tjk->tik", truth.T_true[:, :3, :3], T_track[:, :3, :3])
    rot = np.where(track.tracked, _angle_deg(dR), np.nan)
    trans = np.where(track.tracked, np.linalg.norm(T_track[:, :3, 3] - truth.T_true[:, :3, 3], axis=1) * 1000, np.nan)
    vertex = np.full(len(track.pose), np.nan)
    if truth.skin_world is not None:
        on = track.tracked
        mine = _posed(T_track[on], deformed(model.x0, model.basis, track.b[on], truth.skin))
        vertex[on] = np.sqrt(((mine - truth.skin_world[on]) ** 2).sum(axis=2).mean(axis=1)) * 1000
    return {"rot_err_deg": rot, "trans_err_mm": trans, "vertex_rmse_mm": vertex, "basis_floor_mm": truth.basis_floor_mm,
            "b_true": truth.b_true, "b_surface": truth.b_surface}


def surface_share(rig_folder: Path, model: FaceModel) -> np.ndarray | None:
    """(K,) the share of each component's motion on the face surface (the face rig's skin), or None without a
    rig of the model's vertices: a component that moves the tongue or the teeth no camera sees."""
    from stages.capture.face_rig import PART_SKIN

    face_rig = _face_rig(rig_folder)
    if face_rig is None or face_rig.parts is None or len(face_rig.vertices) != len(model.x0):
        return None
    energy = (model.basis**2).sum(axis=2)  # (K, N)
    return energy[:, face_rig.parts == PART_SKIN].sum(axis=1) / energy.sum(axis=1)


def component_errors(b: np.ndarray, truth: np.ndarray, surface: np.ndarray | None) -> dict[str, np.ndarray]:
    """Per component of tracked weights b (T, K) against the truth's (T, K), in units of the truth's spread over
    the recording: rms and bias (K,), spread (K,), used (moved by more than 1 % of the most moved one: a component
    the recording hardly moves has no scale of its own to be measured in) and seen (used, and moving mostly the
    face surface: one that moves what no camera sees, the tongue, is scored apart)."""
    spread = truth.std(axis=0)
    used = spread > 0.01 * spread.max()
    seen = used & (surface >= 0.5) if surface is not None else used
    normalised = (b - truth) / np.where(used, spread, 1.0)
    return {"rms": np.sqrt((normalised**2).mean(axis=0)), "bias": normalised.mean(axis=0), "spread": spread,
            "used": used, "seen": seen}


def join_chunks(chunks: list[ChunkResult]) -> dict[str, TakeTrack]:
    """Each take's chunks joined in frame order."""
    out = {}
    for take, group in chunks_by_group(chunks).items():
        tracks = [TakeTrack.load(chunk.path / take / f"{chunk.items[0].id.rsplit('/', 1)[1]}.npz") for chunk in group]
        out[take] = TakeTrack.concatenate(tracks)
    return out


def stage_metrics(chunks: list[ChunkResult], takes: dict[str, tuple[TakeTrack, dict]],
                  surface: np.ndarray | None = None) -> dict[str, float]:
    """The stage's figures; surface (K,): each component's share of motion on the face surface (surface_share)."""
    tracks = [t for t, _ in takes.values()]
    tracked = np.concatenate([t.tracked for t in tracks])
    frames = sum(c.metrics["frames"] for c in chunks)
    rmse = np.concatenate([t.rmse_px for t in tracks])
    metrics = {"frames": frames, "fps": frames / max(sum(c.metrics["seconds"] for c in chunks), 1e-9),
               "tracked_frac": float(tracked.mean()),
               "converged_frac": float(np.concatenate([t.converged for t in tracks])[tracked].mean()),
               "landmark_rmse_px": float(np.sqrt(np.mean(rmse[tracked] ** 2))),
               "iterations_mean": float(np.concatenate([t.iterations for t in tracks])[tracked].mean())}
    extras = [e for _, e in takes.values()]
    if extras and "rot_err_deg" in extras[0]:
        joined = {k: np.concatenate([e[k] for e in extras]) for k in extras[0] if k != "frames"}
        metrics.update({"rot_err_deg": float(np.nanmean(joined["rot_err_deg"])),
                        "trans_err_mm": float(np.nanmean(joined["trans_err_mm"]))})
        if np.isfinite(joined["vertex_rmse_mm"]).any():
            blend = component_errors(np.concatenate([t.b for t in tracks])[tracked], joined["b_true"][tracked], surface)
            used, seen = blend["used"], blend["seen"]
            floor = component_errors(joined["b_surface"][tracked], joined["b_true"][tracked], surface)
            metrics.update({"vertex_rmse_mm": float(np.sqrt(np.nanmean(joined["vertex_rmse_mm"] ** 2))),
                            "basis_floor_mm": float(np.sqrt(np.nanmean(joined["basis_floor_mm"] ** 2))),
                            "blend_rmse": float(np.sqrt(np.mean(blend["rms"][seen] ** 2))),
                            "blend_floor": float(np.sqrt(np.mean(floor["rms"][seen] ** 2))),
                            "blend_rmse_all": float(np.sqrt(np.mean(blend["rms"][used] ** 2))),
                            "blend_components": int(seen.sum()), "blend_components_hidden": int((used & ~seen).sum())})
    return metrics
