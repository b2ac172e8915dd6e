"""The actor's face model: neutral x0, PCA basis B of expression deformations, UVs, landmarks, ROI.

x = x0 + sum_k b_k B_k, with B orthonormal over the stacked coordinates of the geometric vertices (metres),
computed by SVD of the face rig's expression targets (each target one sample, the neutral the reference); a copy
split off at a UV seam carries its vertex's rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import UserError
from stages.mesh_geometry import geometric_vertices

# Landmarks that bound the default texture-space ROI: the lower jaw, the nose base and the mouth.
ROI_LANDMARKS = list(range(2, 15)) + list(range(31, 36)) + list(range(48, 68))


@dataclass
class FaceModel:
    x0: np.ndarray  # (N, 3)
    basis: np.ndarray  # (K, N, 3), orthonormal over the geometric vertices
    singular_values: np.ndarray  # of all targets, descending
    faces: np.ndarray  # (F, 3)
    uvs: np.ndarray  # (N, 2)
    landmarks: np.ndarray  # (68,)
    roi: tuple[float, float, float, float]  # u0, v0, u1, v1
    target_names: list[str]
    weld: np.ndarray  # (N,) each vertex's geometric vertex: itself, or the first copy where UV seams split it

    @property
    def welded_faces(self) -> np.ndarray:
        """faces (F, 3) on geometric vertices: triangles on the two sides of a UV seam share its edge here."""
        return self.weld[self.faces]

    @property
    def explained(self) -> np.ndarray:
        """Cumulative fraction of the targets' deformation energy explained by the first k components."""
        energy = self.singular_values**2
        return np.cumsum(energy) / energy.sum()

    @property
    def spread(self) -> np.ndarray:
        """Each component's standard deviation over the face rig's targets (K,): the scale of the tracker's prior."""
        return self.singular_values[:len(self.basis)] / np.sqrt(len(self.target_names))

    def project(self, delta: np.ndarray) -> np.ndarray:
        """(..., K) the weights of the basis' orthogonal projection of deformations delta (..., N, 3) from x0."""
        kept = geometric_vertices(self.weld)
        flat = delta[..., kept, :].reshape(*delta.shape[:-2], -1)
        return flat @ self.basis[:, kept].reshape(len(self.basis), -1).T

    def save(self, path: Path) -> None:
        np.savez(path, x0=self.x0, basis=self.basis, singular_values=self.singular_values, faces=self.faces,
                 uvs=self.uvs, landmarks=self.landmarks, roi=np.array(self.roi), target_names=np.array(self.target_names),
                 weld=self.weld)

    @classmethod
    def load(cls, path: Path) -> FaceModel:
        with np.load(path) as d:
            return cls(d["x0"], d["basis"], d["singular_values"], d["faces"], d["uvs"], d["landmarks"],
                       tuple(float(v) for v in d["roi"]), [str(n) for n in d["target_names"]], d["weld"])


def pca_basis(targets: dict[str, np.ndarray], components: int, weld: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(basis (k, N, 3), singular values) of the targets' deltas. With `weld` (a mesh split at UV seams) the PCA is
    over the geometric vertices, each counted once, and a seam copy takes its vertex's rows: it moves with it exactly,
    and the seams do not weigh twice in the components."""
    n = len(next(iter(targets.values())))
    kept = np.arange(n) if weld is None else np.flatnonzero(geometric_vertices(weld))
    D = np.stack([targets[name][kept].ravel() for name in targets])  # (targets, 3 kept)
    _, s, vt = np.linalg.svd(D, full_matrices=False)
    k = min(components, len(s))
    # A sign convention makes the basis reproducible: each component's largest entry is positive.
    signs = np.sign(vt[np.arange(k), np.abs(vt[:k]).argmax(1)])
    basis = (vt[:k] * signs[:, None]).reshape(k, len(kept), 3)
    return (basis if weld is None else basis[:, np.searchsorted(kept, weld)]), s


def default_roi(uvs: np.ndarray, landmarks: np.ndarray, margin: float = 0.15) -> tuple[float, float, float, float]:
    pts = uvs[landmarks[ROI_LANDMARKS]]
    lo, hi = pts.min(0), pts.max(0)
    pad = (hi - lo) * margin
    lo, hi = np.clip(lo - pad, 0, 1), np.clip(hi + pad, 0, 1)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def atlas(vertices: np.ndarray, faces: np.ndarray, source: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UVs by xatlas for a rig without them; returns (vertex map, new faces, uvs)."""
    import xatlas

    try:
        vmapping, indices, uvs = xatlas.parametrize(vertices.astype(np.float32), faces.astype(np.uint32))
    except Exception as exc:  # xatlas raises plain RuntimeErrors
        raise UserError(f"{source}: the rig has no UVs and xatlas could not unwrap it ({exc})") from None
    if len(uvs) == 0 or not np.isfinite(uvs).all():
        raise UserError(f"{source}: the rig has no UVs and xatlas returned no usable atlas")
    return vmapping.astype(np.int64), indices.astype(np.int32), uvs.astype(np.float64)


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A reduced mesh by quadric edge collapse (pymeshlab): (the kept vertices' ids (n,), their positions as
    pymeshlab returns them (n, 3), faces (f, 3) on them).

    Without optimal placement every kept vertex is one of the mesh's; its id travels through the collapse as the
    vertex quality, so copies split at a UV seam (equal positions, different UVs) are told apart. A seam is a
    boundary of the split mesh, and boundaries are kept.
    """
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces,
                               v_scalar_array=np.arange(len(vertices), dtype=np.float64)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target_faces), preservenormal=True,
                                                preserveboundary=True, optimalplacement=False)
    m = ms.current_mesh()
    return (np.rint(m.vertex_scalar_array()).astype(np.int64), m.vertex_matrix().astype(np.float64),
            m.face_matrix().astype(np.int32))


def transfer(full: np.ndarray, reduced: np.ndarray) -> np.ndarray:
    """For each reduced vertex, the nearest full-mesh vertex (decimation without optimal placement keeps
    a subset of the vertices, so this is exact for them)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(full).query(reduced)
    return idx
