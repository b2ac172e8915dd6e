"""facemodel: the actor's face rig reduced to x0, a PCA basis B, UVs, 68 landmark ids and the texture ROI.

The face rig comes from the dataset's `rig` source (a folder a studio brings) or, for a synthetic
recording, from the face rig the capture stage rendered (`capture:rig/**`, the only part of capture that
enters this stage's key). Artifact: model.npz (FaceModel), albedo.png when the rig has one, and
reduced.npz when `reduce_faces` asks for a decimated mesh (its basis transferred from the full one).
"""

from __future__ import annotations

import shutil

import numpy as np

from pipeline.context import StageContext
from pipeline.errors import UserError


def run(ctx: StageContext) -> None:
    from stages.capture.face_rig import load_face_rig
    from stages.capture.session import Session
    from stages.mesh_geometry import geometric_vertices, weld_of

    from .model import FaceModel, atlas, decimate, default_roi, pca_basis, transfer
    from .params import FacemodelParams
    from .report import write_report

    p = FacemodelParams.model_validate(ctx.params)
    source = ctx.sources.get("rig")
    folder = source.root if source is not None and source.root is not None else ctx.inputs["capture"].file("rig")
    if not folder.is_dir():
        raise UserError("facemodel: no rig: give the dataset a `rig` source folder, or use a synthetic capture")
    # the actor's rig comes in the recording's units unless the params say otherwise
    scale = p.rig_scale if p.rig_scale is not None else Session.load(ctx.inputs["capture"].path).source_units_scale
    face_rig = load_face_rig(folder, neutral=p.rig_neutral, targets=p.rig_targets,
                             landmarks=p.rig_landmarks or None, scale=scale, exclude=tuple(p.rig_exclude))
    ctx.log.info("face rig %s: %d vertices, %d faces, %d targets", folder, len(face_rig.vertices), len(face_rig.faces),
                 len(face_rig.targets))
    x0, faces, uvs, targets, landmarks = face_rig.vertices, face_rig.faces, face_rig.uvs, face_rig.targets, face_rig.landmarks
    weld = face_rig.weld if face_rig.weld is not None else np.arange(len(x0))
    if uvs is None:
        vmap, faces, uvs = atlas(x0, faces, folder / p.rig_neutral)
        weld = weld_of(vmap)
        kept, first = np.unique(vmap, return_index=True)
        landmarks = first[np.searchsorted(kept, landmarks)]  # each landmark's first copy
        x0 = x0[vmap]
        targets = {k: d[vmap] for k, d in targets.items()}
        ctx.log.info("xatlas: %d vertices after seams", len(x0))
    basis, singular = pca_basis(targets, p.components, weld)
    roi = tuple(float(v) for v in p.roi) if p.roi else default_roi(uvs, landmarks)
    if len(roi) != 4 or not (0 <= roi[0] < roi[2] <= 1 and 0 <= roi[1] < roi[3] <= 1):
        raise UserError(f"facemodel param roi {list(roi)} must be [u0, v0, u1, v1] with 0 <= u0 < u1 <= 1, 0 <= v0 < v1 <= 1")
    model = FaceModel(x0, basis, singular, faces, uvs, landmarks, roi, list(targets), weld)
    model.save(ctx.out_dir / "model.npz")
    if (folder / "albedo.png").exists():
        shutil.copyfile(folder / "albedo.png", ctx.out_dir / "albedo.png")
    k = basis.shape[0]
    copies = int((~geometric_vertices(weld)).sum())
    if copies:
        ctx.log.info("UV seams: %d vertices split into %d", len(x0) - copies, len(x0))
    ctx.metrics.update({"vertices": len(x0), "seam_copies": copies, "faces": len(faces), "targets": len(targets), "components": k,
                        "explained_variance": float(model.explained[k - 1])})
    if 0 < p.reduce_faces < len(faces):
        idx, verts_r, faces_r = decimate(x0, faces, p.reduce_faces)
        reduced = FaceModel(x0[idx], basis[:, idx], singular, faces_r, uvs[idx],
                            transfer(x0[idx], x0[landmarks]), roi, list(targets), weld_of(weld[idx]))
        reduced.save(ctx.out_dir / "reduced.npz")
        ctx.metrics["reduced_faces"] = len(faces_r)
        ctx.metrics["reduced_transfer_err_mm"] = float(np.linalg.norm(x0[idx] - verts_r, axis=1).max() * 1000)
    write_report(ctx, model, folder)
