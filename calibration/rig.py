"""Joint rig extrinsics from synchronised board captures.

Each camera's board poses (from its intrinsic solve) give relative camera poses wherever two
cameras saw the same capture. A maximum spanning tree of the overlap graph (edge weight: shared
captures) chains them to the first camera, which defines the world frame. Then one sparse
least-squares problem refines every camera pose and every board pose (optionally the intrinsics
too) on all corner observations, with a robust (soft L1) loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from pipeline.errors import UserError

from .boards import BoardSpec
from .camera import Camera
from .intrinsics import IntrinsicResult


def _T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def _rt(T: np.ndarray) -> np.ndarray:
    return np.concatenate([cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]])


def spanning_tree(cameras: list[str], shared: dict[tuple[str, str], int]) -> list[tuple[str, str]]:
    """Edges (parent, child) of a maximum spanning tree rooted at cameras[0] (Prim's algorithm)."""
    inside, edges = {cameras[0]}, []
    while len(inside) < len(cameras):
        best = None
        for (a, b), n in shared.items():
            for p, c in ((a, b), (b, a)):
                if p in inside and c not in inside and n > 0 and (best is None or n > best[2]):
                    best = (p, c, n)
        if best is None:
            missing = [c for c in cameras if c not in inside]
            raise UserError(f"camera {missing[0]} never shares a board capture with {', '.join(sorted(inside))}: "
                            "the rig cannot be connected; record captures that it sees together with its neighbours")
        inside.add(best[1])
        edges.append((best[0], best[1]))
    return edges


@dataclass
class RigResult:
    cameras: list[Camera]
    board_poses: dict[str, np.ndarray]  # capture -> board-to-world 4x4
    residuals: dict[tuple[str, str], np.ndarray]  # (camera, capture) -> (N, 2) observed - projected
    points: dict[tuple[str, str], np.ndarray]  # (camera, capture) -> (N, 2) the observed pixels
    rms: float
    tree: list[tuple[str, str]]


def calibrate_rig(results: dict[str, IntrinsicResult], observations: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]],
                  board: BoardSpec, refine_intrinsics: bool = False, free_dist: list[int] | None = None) -> RigResult:
    """results: per camera; observations: (camera, capture) -> (corner ids, pixels). With refine_intrinsics,
    fx, fy, cx, cy and the distortion coefficients indexed by `free_dist` (default: all) are refined too."""
    names = list(results)
    poses = {c: {v: _T(r, t) for v, r, t in zip(res.views, res.rvecs, res.tvecs)} for c, res in results.items()}
    shared = {(a, b): len(set(poses[a]) & set(poses[b])) for i, a in enumerate(names) for b in names[i + 1:]}
    tree = spanning_tree(names, shared)
    cam_world = {names[0]: np.eye(4)}  # world-to-camera
    for parent, child in tree:
        common = sorted(set(poses[parent]) & set(poses[child]))
        # T_child = T_board->child @ inv(T_board->parent) @ T_parent; averaged over the shared captures
        estimates = [poses[child][v] @ np.linalg.inv(poses[parent][v]) @ cam_world[parent] for v in common]
        rvecs = np.array([_rt(E)[:3] for E in estimates])
        tvecs = np.array([E[:3, 3] for E in estimates])
        cam_world[child] = _T(np.median(rvecs, 0), np.median(tvecs, 0))
    captures = sorted({v for c in names for v in poses[c]})
    board_world = {}
    for v in captures:
        seen = [c for c in names if v in poses[c]]
        board_world[v] = np.linalg.inv(cam_world[seen[0]]) @ poses[seen[0]][v]
    obs = [(c, v, ids, px) for (c, v), (ids, px) in observations.items() if v in board_world and c in cam_world]
    obj = board.object_points()
    cams = {c: results[c].camera for c in names}
    n_cam, n_board = len(names), len(captures)
    cam_index, board_index = {c: i for i, c in enumerate(names)}, {v: i for i, v in enumerate(captures)}
    free = list(range(len(cams[names[0]].dist))) if free_dist is None else free_dist
    n_intr = 4 + len(free) if refine_intrinsics else 0

    def unpack(x: np.ndarray):
        ext = np.vstack([np.zeros(6), x[:6 * (n_cam - 1)].reshape(-1, 6)])
        bp = x[6 * (n_cam - 1):6 * (n_cam - 1) + 6 * n_board].reshape(-1, 6)
        intr = x[6 * (n_cam - 1) + 6 * n_board:].reshape(n_cam, -1) if refine_intrinsics else None
        return ext, bp, intr

    def intrinsics_of(i: int, intr):
        cam = cams[names[i]]
        if intr is None:
            return cam.K, cam.dist
        fx, fy, cx, cy = intr[i, :4]
        dist = cam.dist.copy()
        dist[free] = intr[i, 4:]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), dist

    def residual(x: np.ndarray) -> np.ndarray:
        ext, bp, intr = unpack(x)
        out = []
        for c, v, ids, px in obs:
            i, j = cam_index[c], board_index[v]
            Tb = _T(bp[j, :3], bp[j, 3:])
            world = obj[ids] @ Tb[:3, :3].T + Tb[:3, 3]
            K, dist = intrinsics_of(i, intr)
            proj = cv2.projectPoints(world.reshape(-1, 1, 3), ext[i, :3], ext[i, 3:], K, dist)[0].reshape(-1, 2)
            out.append((px - proj).ravel())
        return np.concatenate(out)

    x0 = np.concatenate([np.concatenate([_rt(cam_world[c]) for c in names[1:]]) if n_cam > 1 else np.zeros(0),
                         np.concatenate([_rt(board_world[v]) for v in captures])])
    if refine_intrinsics:
        x0 = np.concatenate([x0, np.concatenate([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *c.dist[free]]
                                                 for c in cams.values()])])
    sparsity = lil_matrix((sum(2 * len(o[2]) for o in obs), len(x0)), dtype=int)
    row = 0
    for c, v, ids, _ in obs:
        i, j = cam_index[c], board_index[v]
        rows = slice(row, row + 2 * len(ids))
        if i > 0:
            sparsity[rows, 6 * (i - 1):6 * i] = 1
        sparsity[rows, 6 * (n_cam - 1) + 6 * j:6 * (n_cam - 1) + 6 * (j + 1)] = 1
        if refine_intrinsics:
            base = 6 * (n_cam - 1) + 6 * n_board + n_intr * i
            sparsity[rows, base:base + n_intr] = 1
        row += 2 * len(ids)
    sol = least_squares(residual, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=1.0, x_scale="jac",
                        xtol=1e-12, ftol=1e-12, max_nfev=200)
    ext, bp, intr = unpack(sol.x)
    r = residual(sol.x).reshape(-1, 2)
    out_cams, residuals, points, k = [], {}, {}, 0
    for c, v, ids, px in obs:
        residuals[(c, v)] = r[k:k + len(ids)]
        points[(c, v)] = px
        k += len(ids)
    for i, c in enumerate(names):
        K, dist = intrinsics_of(i, intr)
        T = _T(ext[i, :3], ext[i, 3:])
        mine = [residuals[key] for key in residuals if key[0] == c]
        rms = float(np.sqrt((np.concatenate(mine) ** 2).sum(1).mean())) if mine else None
        out_cams.append(Camera(c, cams[c].width, cams[c].height, K, np.asarray(dist), T[:3, :3], T[:3, 3], rms_px=rms))
    boards = {v: _T(bp[j, :3], bp[j, 3:]) for v, j in board_index.items()}
    return RigResult(out_cams, boards, residuals, points, float(np.sqrt((r**2).sum(1).mean())), tree)


def pose_errors(estimate: list[Camera], truth: dict[str, Camera]) -> tuple[float, float]:
    """Worst rotation (degrees) and camera-centre (mm) error after the rigid alignment of the estimated
    camera centres to the true ones (Kabsch): the world frame is a choice, not an error."""
    ce = np.array([c.centre for c in estimate])
    cg = np.array([truth[c.id].centre for c in estimate])
    me, mg = ce.mean(0), cg.mean(0)
    U, _, Vt = np.linalg.svd((ce - me).T @ (cg - mg))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    A = Vt.T @ D @ U.T  # estimate frame -> true frame
    rot, trans = 0.0, 0.0
    for c, e, g in zip(estimate, ce, cg):
        dR = (c.R @ A.T) @ truth[c.id].R.T
        rot = max(rot, float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
        trans = max(trans, float(np.linalg.norm(A @ (e - me) + mg - g) * 1000))
    return rot, trans
