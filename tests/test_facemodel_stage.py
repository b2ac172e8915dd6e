"""docs/stages/facemodel.md through the stage, on a small hand-made rig (a bumpy 14 x 14 grid, 16 targets):
`reduce_faces` and `reduced_transfer_err_mm`, the ROI and its `roi` override, the sign convention of the basis,
explained variance as what the basis leaves of the targets, and xatlas's remap of a rig without UVs.
Each run is `facestudio run --until facemodel` on a two-camera recording of a few 64 x 48 frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO, facestudio
from test_recording_format import make_recording

from stages.capture.face_rig import load_face_rig, write_obj
from stages.facemodel.model import FaceModel

GRID = 14
# landmark ids per group: the default ROI is the UV box of the lower face (jaw 2-14, nose base 31-35, mouth
# 48-67); every other landmark sits on the top rows, outside it
LOWER_FACE = list(range(2, 15)) + list(range(31, 36)) + list(range(48, 68))


def _grid(n: int = GRID):
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([u * 0.1, v * 0.1, 0.01 * np.sin(3 * u) * np.cos(4 * v) + 0.004 * u * u], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    faces = np.concatenate([np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:]], -1).reshape(-1, 3),
                            np.stack([idx[:-1, :-1], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 3)])
    return verts, faces, np.stack([u, v], -1).reshape(-1, 2), idx


def _landmarks(idx: np.ndarray) -> list[int]:
    """Lower-face landmarks on rows 2-5, columns 3-9 (UV box [3/13, 2/13] - [9/13, 5/13]); the rest on row 12."""
    lower = [int(idx[2 + i % 4, 3 + i % 7]) for i in range(len(LOWER_FACE))]
    lower[0], lower[1] = int(idx[2, 3]), int(idx[5, 9])  # the box's corners are landmarks
    ids = [int(idx[12, i % GRID]) for i in range(68)]
    for lm, vid in zip(LOWER_FACE, lower):
        ids[lm] = vid
    return ids


def write_grid_rig(folder: Path, uvs: bool = True, sign: float = 1.0, seed: int = 0,
                   mesh: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """neutral.obj, 16 targets/<name>.obj of random smooth displacements of decreasing size, landmarks.json."""
    verts, faces, uv, idx = _grid()
    if mesh is not None:
        verts, faces = mesh
    verts = np.round(verts, 7)  # on the OBJ's 7-decimal grid, so a mirrored target's delta is exactly the negation
    rng = np.random.default_rng(seed)
    (folder / "targets").mkdir(parents=True)
    write_obj(folder / "neutral.obj", verts, faces, uv if uvs and mesh is None else None)
    for t in range(16):
        centre = rng.uniform(0, 0.1, 3)
        bump = np.exp(-((verts - centre) ** 2).sum(1) / 0.03**2)[:, None] * rng.normal(0, 1, 3)
        noise = rng.normal(0, 0.2, verts.shape)
        delta = np.round(0.004 * 0.8**t * (bump + noise), 7)
        write_obj(folder / "targets" / f"t{t:02d}.obj", verts + sign * delta, faces)
    ids = _landmarks(idx) if mesh is None else [i % len(verts) for i in range(68)]
    (folder / "landmarks.json").write_text(json.dumps({"landmarks": ids}))


def run_facemodel(tmp_path: Path, rig: Path, check: bool = True, **params):
    recording = tmp_path / "rec"
    if not recording.exists():
        make_recording(recording, takes={"t1": 2})
    spec = tmp_path / f"spec-{rig.name}.yaml"
    spec.write_text(yaml.safe_dump({"name": "hand-made", "dag": str(REPO / "dag.yaml"),
                                    "sources": {"recording": str(recording), "rig": str(rig)},
                                    "params": {"capture": {"mode": "recording"}, "facemodel": params}}))
    proc = facestudio("run", "--dataset", str(spec), "--store", str(tmp_path / "s"), "--until", "facemodel", "--json",
                      check=check, timeout=180)
    if not check:
        return proc
    summary = json.loads(proc.stdout)
    art = tmp_path / "s" / "facemodel" / summary["stages"]["facemodel"]["key"]
    return art, json.loads((art / "manifest.json").read_text())["metrics"]


def _rows(a: np.ndarray) -> dict[tuple, int]:
    return {tuple(r): i for i, r in enumerate(a)}


def test_reduce_faces_keeps_a_vertex_subset_and_transfers_the_basis(tmp_path):
    write_grid_rig(tmp_path / "rig")
    art, metrics = run_facemodel(tmp_path, tmp_path / "rig", reduce_faces=150)
    full = FaceModel.load(art / "model.npz")
    reduced = FaceModel.load(art / "reduced.npz")
    assert metrics["faces"] == 2 * 13 * 13 and len(full.faces) == 338
    assert metrics["reduced_faces"] == len(reduced.faces) and 100 <= len(reduced.faces) <= 150
    assert metrics["reduced_transfer_err_mm"] <= 1e-9  # no optimal placement: every kept vertex is an original
    assert reduced.faces.min() >= 0 and reduced.faces.max() < len(reduced.x0) < len(full.x0)
    where = _rows(full.x0)
    idx = np.array([where[tuple(p)] for p in reduced.x0])  # each reduced vertex is, exactly, one of the full mesh
    assert len(set(idx.tolist())) == len(idx)
    np.testing.assert_array_equal(reduced.basis, full.basis[:, idx])  # the basis, transferred vertex by vertex
    np.testing.assert_array_equal(reduced.uvs, full.uvs[idx])
    np.testing.assert_array_equal(reduced.singular_values, full.singular_values)
    assert reduced.roi == full.roi and reduced.target_names == full.target_names
    for lm, rlm in zip(full.landmarks, reduced.landmarks):  # each landmark: the nearest kept vertex
        d = np.linalg.norm(reduced.x0 - full.x0[lm], axis=1)
        assert d[rlm] == d.min()


def test_no_reduced_mesh_unless_asked(tmp_path):
    write_grid_rig(tmp_path / "rig")
    art, metrics = run_facemodel(tmp_path, tmp_path / "rig")
    assert not (art / "reduced.npz").exists()
    assert "reduced_faces" not in metrics and "reduced_transfer_err_mm" not in metrics
    art, metrics = run_facemodel(tmp_path, tmp_path / "rig", reduce_faces=338)  # not fewer faces than there are
    assert not (art / "reduced.npz").exists() and "reduced_faces" not in metrics


def test_roi_defaults_to_the_lower_face_and_the_param_overrides_it(tmp_path):
    write_grid_rig(tmp_path / "rig")
    art, _ = run_facemodel(tmp_path, tmp_path / "rig")
    lo, hi = np.array([3, 2]) / 13, np.array([9, 5]) / 13  # the UV box of the lower-face landmarks
    pad = 0.15 * (hi - lo)
    np.testing.assert_allclose(FaceModel.load(art / "model.npz").roi, [*(lo - pad), *(hi + pad)], atol=1e-6)
    art, _ = run_facemodel(tmp_path, tmp_path / "rig", roi=[0.1, 0.2, 0.6, 0.7])
    assert FaceModel.load(art / "model.npz").roi == (0.1, 0.2, 0.6, 0.7)
    proc = run_facemodel(tmp_path, tmp_path / "rig", check=False, roi=[0.6, 0.2, 0.1, 0.7])
    assert proc.returncode == 2 and "roi [0.6, 0.2, 0.1, 0.7] must be [u0, v0, u1, v1]" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_basis_components_are_signed_so_their_largest_entry_is_positive(tmp_path):
    """The sign convention makes the basis reproducible: the rig with every target mirrored through the neutral
    (displacements negated) spans the same modes, and gives the very same basis."""
    write_grid_rig(tmp_path / "rig")
    write_grid_rig(tmp_path / "mirrored", sign=-1.0)
    art, _ = run_facemodel(tmp_path, tmp_path / "rig")
    model = FaceModel.load(art / "model.npz")
    flat = model.basis.reshape(len(model.basis), -1)
    rig = load_face_rig(tmp_path / "rig")
    D = np.stack([rig.targets[n].ravel() for n in model.target_names])
    _, _, vt = np.linalg.svd(D, full_matrices=False)
    for k, b in enumerate(flat):
        largest = np.abs(b).argmax()
        assert b[largest] > 0, k
        sign = np.sign(b @ vt[k])  # each component is the k-th singular vector, up to that sign
        np.testing.assert_allclose(b, sign * vt[k], atol=1e-9)
    negatives = sum(np.sign(vt[k, np.abs(vt[k]).argmax()]) < 0 for k in range(len(flat)))
    assert negatives > 0  # the raw SVD gives some components the other sign: the convention is doing work
    mirrored, _ = run_facemodel(tmp_path, tmp_path / "mirrored")
    np.testing.assert_allclose(FaceModel.load(mirrored / "model.npz").basis, model.basis, atol=1e-9)


def test_explained_variance_is_what_the_basis_leaves_of_the_targets(tmp_path):
    write_grid_rig(tmp_path / "rig")
    art, metrics = run_facemodel(tmp_path, tmp_path / "rig")
    model = FaceModel.load(art / "model.npz")
    rig = load_face_rig(tmp_path / "rig")
    k = metrics["components"]
    assert k == 15 and metrics["targets"] == 16 and model.target_names == list(rig.targets)
    D = np.stack([rig.targets[n].ravel() for n in model.target_names])
    flat = model.basis.reshape(k, -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(k), atol=1e-9)
    total = (D**2).sum()
    for j in range(1, k + 1):  # the first j components: the targets' energy they leave is 1 - explained[j]
        coeff = D @ flat[:j].T
        residual = ((D - coeff @ flat[:j]) ** 2).sum() / total
        assert residual == pytest.approx(1 - model.explained[j - 1], rel=1e-9, abs=1e-12), j
    residual = ((D - (D @ flat.T) @ flat) ** 2).sum() / total
    assert 1e-4 < residual < 0.05  # 16 targets, 15 components: something is left
    assert metrics["explained_variance"] == pytest.approx(1 - residual, rel=1e-9, abs=1e-12)


def test_rig_without_uvs_is_unwrapped_and_remapped(tmp_path):
    """An octahedron without UVs: xatlas splits it at the seams; the model's mesh, landmarks and basis are the
    rig's, vertex for vertex through the split."""
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float) * 0.05
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    write_grid_rig(tmp_path / "rig", mesh=(v, f))
    art, metrics = run_facemodel(tmp_path, tmp_path / "rig")
    model = FaceModel.load(art / "model.npz")
    rig = load_face_rig(tmp_path / "rig")
    assert rig.uvs is None and metrics["vertices"] == len(model.x0) > len(v)  # split at seams
    assert len(model.uvs) == len(model.x0) and (model.uvs >= 0).all() and (model.uvs <= 1).all()
    np.testing.assert_array_equal(model.x0[model.faces], rig.vertices[rig.faces])  # the same triangles in 3-D
    np.testing.assert_array_equal(model.x0[model.landmarks], rig.vertices[rig.landmarks])
    # vertices split from one original share its position and every basis entry
    where: dict[tuple, list[int]] = {}
    for i, p in enumerate(model.x0):
        where.setdefault(tuple(p), []).append(i)
    assert len(where) == len(v)
    for copies in where.values():
        assert (model.weld[copies] == min(copies)).all()  # the weld names each copy's first one
        for c in copies[1:]:
            np.testing.assert_allclose(model.basis[:, c], model.basis[:, copies[0]], rtol=0, atol=1e-12)


def test_rig_is_read_in_the_recording_units_unless_rig_scale_says(tmp_path):
    """session.yaml `units: cm`: the rig's OBJ lengths are centimetres, so x0 and the basis come out at 1/100; an
    explicit `rig_scale` wins over the recording's units."""
    rig = tmp_path / "rig"
    write_grid_rig(rig)
    make_recording(tmp_path / "rec", takes={"t1": 2}, units="cm")
    neutral = load_face_rig(rig).vertices
    art, _ = run_facemodel(tmp_path, rig)
    model = FaceModel.load(art / "model.npz")
    np.testing.assert_allclose(model.x0, neutral * 0.01, atol=1e-12)
    art_m, _ = run_facemodel(tmp_path, rig, rig_scale=1.0)
    unscaled = FaceModel.load(art_m / "model.npz")
    np.testing.assert_allclose(unscaled.x0, neutral, atol=1e-12)
    np.testing.assert_allclose(unscaled.singular_values, model.singular_values * 100, rtol=1e-9)
