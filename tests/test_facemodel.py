"""The facemodel stage: the PCA basis, the ICT-FaceKit rig, decimation, and bad rigs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import facestudio, ict_landmarks, shared_dataset, tiny_variant


def _tiny_spec_with(tmp_path: Path, sources: dict, facemodel: dict) -> Path:
    def edit(doc: dict) -> None:
        doc["sources"] = sources
        doc["params"]["facemodel"] = facemodel

    return tiny_variant(tmp_path / "spec.yaml", edit)


def test_procedural_rig_model(tiny):
    from stages.capture.face_rig import load_face_rig
    from stages.facemodel.model import FaceModel

    model = FaceModel.load(tiny.artifact("facemodel") / "model.npz")
    k, n = model.basis.shape[:2]
    assert k == 15 and n == len(model.x0)
    flat = model.basis.reshape(k, -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(k), atol=1e-9)
    # explained variance from the rig's own targets, not the model's singular values: what the 15 components
    # leave of them, projected onto the basis, is 1 - explained
    rig = load_face_rig(tiny.artifact("capture") / "rig")
    assert model.target_names == list(rig.targets) and len(rig.targets) == 16
    np.testing.assert_array_equal(model.x0, rig.vertices)
    D = np.stack([rig.targets[name].ravel() for name in model.target_names])
    residual = ((D - (D @ flat.T) @ flat) ** 2).sum() / (D**2).sum()
    manifest = json.loads((tiny.artifact("facemodel") / "manifest.json").read_text())
    assert manifest["metrics"]["explained_variance"] == pytest.approx(1 - residual, rel=1e-9, abs=1e-12)
    assert 1 - residual >= 0.9999  # docs/stages/facemodel.md: 16 targets, 15 components explain 99.99 %
    u0, v0, u1, v1 = model.roi
    mouth = model.uvs[model.landmarks[48:68]]
    assert (mouth[:, 0] > u0).all() and (mouth[:, 0] < u1).all() and (mouth[:, 1] > v0).all() and (mouth[:, 1] < v1).all()
    eyes = model.uvs[model.landmarks[36:48]]
    assert (eyes[:, 1] > v1).all()  # the ROI is the lower face
    assert set(manifest["inputs"]) == {"capture"}


def test_ict_facekit_rig_through_the_stage(tiny_copy, tmp_path):
    ict = shared_dataset("ict-facekit")
    spec = _tiny_spec_with(tmp_path, {"rig": str(ict / "FaceXModel")}, {
        "rig_neutral": "generic_neutral_mesh.obj", "rig_targets": "*.obj", "rig_scale": 0.01,
        "rig_landmarks": ict_landmarks(ict)})
    summary = json.loads(facestudio("run", "--dataset", str(spec), "--store", str(tiny_copy.store), "--until",
                                    "facemodel", "--json").stdout)
    assert summary["stages"]["capture"]["state"] == "cached"  # the rig source is not capture's business
    metrics = json.loads((tiny_copy.store / "facemodel" / summary["stages"]["facemodel"]["key"]
                          / "manifest.json").read_text())["metrics"]
    print("ICT-FaceKit: 15 components explain", metrics["explained_variance"])
    # 26,719 vertices, 1,997 of them on UV seams with a second UV (28,911 vt lines, some of them equal)
    assert metrics["targets"] == 57 and metrics["vertices"] == 26719 + 1997 and metrics["seam_copies"] == 1997
    assert metrics["explained_variance"] >= 0.90
    from stages.capture.face_rig import read_obj
    from stages.facemodel.model import FaceModel

    model = FaceModel.load(tiny_copy.store / "facemodel" / summary["stages"]["facemodel"]["key"] / "model.npz")
    obj = read_obj(ict / "FaceXModel" / "generic_neutral_mesh.obj")
    # every corner keeps the UV the file gives it (collapsed to one UV per vertex, 3,736 triangles had a wrong one)
    np.testing.assert_array_equal(model.uvs[model.faces], obj.corner_uvs)
    np.testing.assert_array_equal(model.welded_faces, obj.faces)  # the weld gives back the rig's own topology
    np.testing.assert_array_equal(model.x0[model.weld], model.x0)  # copies sit where their vertex is
    np.testing.assert_array_equal(model.basis[:, model.weld], model.basis)  # and move with it
    # orthonormal over the geometric vertices, each once: a component projects onto itself
    np.testing.assert_allclose(model.project(model.basis[3]), np.eye(len(model.basis))[3], atol=1e-12)
    np.testing.assert_allclose(model.project(model.basis[[3, 7]]), np.eye(len(model.basis))[[3, 7]], atol=1e-12)  # batched
    np.testing.assert_array_equal(model.landmarks, ict_landmarks(ict))  # originals keep their ids


def test_decimated_mesh_carries_the_basis(tiny):
    from stages.facemodel.model import FaceModel, decimate

    model = FaceModel.load(tiny.artifact("facemodel") / "model.npz")
    idx, verts, faces = decimate(model.x0, model.faces, 6000)
    assert 5000 <= len(faces) <= 6500
    np.testing.assert_array_equal(model.x0[idx], verts)  # no optimal placement: a vertex subset, ids carried along
    assert len(np.unique(idx)) == len(idx) and faces.max() < len(idx)


def _write_face_rig(folder: Path, n_targets: int = 2) -> None:
    from stages.capture.face_rig import write_obj

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0.3]], float) * 0.1
    f = np.array([[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4]])
    (folder / "targets").mkdir(parents=True)
    write_obj(folder / "neutral.obj", v, f)
    for i in range(n_targets):
        moved = v.copy()
        moved[4, 2] += 0.01 * (i + 1)
        moved[i, 0] += 0.005
        write_obj(folder / "targets" / f"t{i}.obj", moved, f)
    (folder / "landmarks.json").write_text(json.dumps({"landmarks": [i % 5 for i in range(68)]}))


def test_rig_without_uvs_is_unwrapped_by_xatlas():
    """A closed pyramid (no way to unwrap it without cutting): xatlas splits vertices at the seams, and its
    vertex map takes every new triangle back to the same three 3-D points as the original one."""
    from stages.facemodel.model import atlas

    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0.3]], float) * 0.1
    faces_in = np.array([[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4], [0, 2, 1], [1, 2, 3]])  # sides and base
    vmap, faces, uvs = atlas(vertices, faces_in, Path("neutral.obj"))
    assert len(vmap) == len(uvs) > len(vertices)  # split at seams
    assert set(vmap.tolist()) == set(range(5))
    np.testing.assert_array_equal(vmap[faces], faces_in)  # triangle for triangle, corner for corner
    np.testing.assert_array_equal(vertices[vmap][faces], vertices[faces_in])  # the same 3-D points
    assert (uvs >= 0).all() and (uvs <= 1).all()
    a, b = uvs[faces[:, 1]] - uvs[faces[:, 0]], uvs[faces[:, 2]] - uvs[faces[:, 0]]
    area = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    assert (np.abs(area) > 1e-6).all()  # no triangle collapsed in the atlas


def test_xatlas_failure_is_a_clear_error(tmp_path, monkeypatch):
    import xatlas

    from pipeline.errors import UserError
    from stages.facemodel.model import atlas

    def broken(*_):
        raise RuntimeError("no charts")

    monkeypatch.setattr(xatlas, "parametrize", broken)
    with pytest.raises(UserError, match=r"neutral.obj: the rig has no UVs and xatlas could not unwrap it \(no charts\)"):
        atlas(np.zeros((3, 3)), np.array([[0, 1, 2]]), tmp_path / "neutral.obj")


def _break_topology(rig: Path) -> None:
    lines = (rig / "targets" / "t1.obj").read_text().splitlines()
    (rig / "targets" / "t1.obj").write_text("\n".join(lines[:-1]) + "\n")


def _nan_vertex(rig: Path) -> None:
    text = (rig / "targets" / "t1.obj").read_text()
    assert "v 0.0000000 0.0000000 0.0000000" in text
    (rig / "targets" / "t1.obj").write_text(text.replace("v 0.0000000 0.0000000 0.0000000", "v nan 0 0", 1))


def _landmark_out_of_range(rig: Path) -> None:
    (rig / "landmarks.json").write_text(json.dumps({"landmarks": [7] + [0] * 67}))


@pytest.mark.parametrize("mutate, expected", [
    (_break_topology, "t1.obj: topology differs from neutral.obj"),
    (_nan_vertex, "t1.obj: NaN or infinite vertex coordinates"),
    (_landmark_out_of_range, "landmark id 7 is out of range (the mesh has 5 vertices)"),
])
def test_bad_rig_gives_one_clear_error(tiny_copy, tmp_path, mutate, expected):
    rig = tmp_path / "rig"
    _write_face_rig(rig)
    mutate(rig)
    spec = _tiny_spec_with(tmp_path, {"rig": str(rig)}, {})
    proc = facestudio("run", "--dataset", str(spec), "--store", str(tiny_copy.store), "--until", "facemodel", check=False)
    assert proc.returncode == 2, proc.stderr
    assert expected in proc.stderr and "Traceback" not in proc.stderr
