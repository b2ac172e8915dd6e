"""Joint rig extrinsics from synchronised board captures.

Each camera's board poses (from its intrinsic solve) give relative camera poses wherever two
cameras saw the same capture. A maximum spanning tree of the overlap graph (edge weight: shared
captures) chains them to the first camera, which defines the world frame. Then one sparse
least-squares problem refines every camera pose and every board pose (optionally the intrinsics
too) on all corner observations, with a robust (soft L1) loss.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse import csr_matrix

from .boards import BoardSpec
from .camera import Camera
from .errors import CalibrationError
from .intrinsics import IntrinsicResult
from .poses import T_from_rt6, T_from_rvec_tvec, rt6_from_T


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
            raise CalibrationError(f"camera {missing[0]} never shares a board capture with {', '.join(sorted(inside))}: "
                                   "the rig cannot be connected; record captures that it sees together with its neighbours")
        inside.add(best[1])
        edges.append((best[0], best[1]))
    return edges


def robust_least_squares(residual: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], csr_matrix],
                         x0: np.ndarray, f_scale: float = 1.0, max_iter: int = 100, rtol: float = 1e-10) -> np.ndarray:
    """Levenberg-Marquardt on the normal equations with a soft-L1 loss (iteratively reweighted).

    A rig has few parameters (hundreds) but many residuals (10^5): the dense normal matrix is small and
    one Cholesky solve per step beats an iterative sparse solver by two orders of magnitude."""
    def cost(r: np.ndarray) -> float:
        return float(2 * (np.sqrt(1 + (r / f_scale) ** 2) - 1).sum())

    x, r = x0.copy(), residual(x0)
    current, damping = cost(r), 1e-4
    for _ in range(max_iter):
        J = jacobian(x)
        weight = 1 / np.sqrt(1 + (r / f_scale) ** 2)  # the soft-L1 loss's IRLS weight per residual
        JtW = J.T.multiply(weight).tocsr()
        A, g = (JtW @ J).toarray(), JtW @ r
        diag = np.maximum(np.diag(A), 1e-12)
        while True:
            step = -cho_solve(cho_factor(A + damping * np.diag(diag)), g)
            r_new = residual(x + step)
            new = cost(r_new)
            if new < current:
                break
            damping *= 10
            if damping > 1e12:
                return x
        x, r = x + step, r_new
        done = current - new <= rtol * current or np.linalg.norm(step) <= rtol * (np.linalg.norm(x) + rtol)
        current, damping = new, max(damping / 10, 1e-9)
        if done:
            break
    return x


@dataclass
class RigResult:
    cameras: list[Camera]
    T_world_board: dict[str, np.ndarray]  # capture -> 4x4 board-to-world
    residuals: dict[tuple[str, str], np.ndarray]  # (camera, capture) -> (N, 2) observed - projected
    points: dict[tuple[str, str], np.ndarray]  # (camera, capture) -> (N, 2) the observed pixels
    rms: float
    tree: list[tuple[str, str]]


def calibrate_rig(results: dict[str, IntrinsicResult], observations: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]],
                  board: BoardSpec, refine_intrinsics: bool = False, free_dist: list[int] | None = None) -> RigResult:
    """results: per camera; observations: (camera, capture) -> (corner ids, pixels). With refine_intrinsics,
    fx, fy, cx, cy and the distortion coefficients indexed by `free_dist` (default: all) are refined too."""
    names = list(results)
    # camera -> capture -> board-to-camera, from each camera's intrinsic solve
    T_cam_board = {c: dict(zip(res.views, T_from_rvec_tvec(np.array(res.rvecs), np.array(res.tvecs))))
                   for c, res in results.items()}
    shared = {(a, b): len(set(T_cam_board[a]) & set(T_cam_board[b])) for i, a in enumerate(names) for b in names[i + 1:]}
    tree = spanning_tree(names, shared)
    T_cam_world = {names[0]: np.eye(4)}  # the first camera defines the world frame
    for parent, child in tree:
        common = sorted(set(T_cam_board[parent]) & set(T_cam_board[child]))
        # T_child_world = T_child_board @ T_board_parent @ T_parent_world, averaged over the shared captures
        estimates = np.array([T_cam_board[child][v] @ np.linalg.inv(T_cam_board[parent][v]) @ T_cam_world[parent]
                              for v in common])
        T_cam_world[child] = T_from_rt6(np.median(rt6_from_T(estimates), 0))
    # board poses with corners
    captures = sorted({v for c, v in observations if c in T_cam_board and v in T_cam_board[c]})
    T_world_board = {}
    for v in captures:
        # from the camera that saw most of it: a pose from a few corners at an image edge can be far off
        best = max((c for c in names if v in T_cam_board[c]), key=lambda c: len(observations.get((c, v), ((),))[0]))
        T_world_board[v] = np.linalg.inv(T_cam_world[best]) @ T_cam_board[best][v]
    obs = [(c, v, ids, px) for (c, v), (ids, px) in observations.items() if v in T_world_board and c in T_cam_world]
    obj = board.object_points()
    cams = {c: results[c].camera for c in names}
    n_cam, n_board = len(names), len(captures)
    cam_index, board_index = {c: i for i, c in enumerate(names)}, {v: i for i, v in enumerate(captures)}
    free = list(range(len(cams[names[0]].dist))) if free_dist is None else list(free_dist)
    n_intr = 4 + len(free) if refine_intrinsics else 0
    n_ext, n_bp = 6 * (n_cam - 1), 6 * n_board
    # parameters: rt6 of every camera but the first (world to camera), rt6 of every board (board to world)
    x0 = np.concatenate([rt6_from_T(np.array([T_cam_world[c] for c in names[1:]]).reshape(-1, 4, 4)).ravel(),
                         rt6_from_T(np.array([T_world_board[v] for v in captures])).ravel()])
    if refine_intrinsics:
        x0 = np.concatenate([x0, np.concatenate([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *c.dist[free]]
                                                 for c in cams.values()])])

    def unpack(x: np.ndarray):
        ext = np.vstack([np.zeros(6), x[:n_ext].reshape(-1, 6)])
        bp = x[n_ext:n_ext + n_bp].reshape(-1, 6)
        intr = x[n_ext + n_bp:].reshape(n_cam, -1) if refine_intrinsics else None
        return ext, bp, intr

    def intrinsics_of(i: int, intr):
        cam = cams[names[i]]
        if intr is None:
            return cam.K, cam.dist
        fx, fy, cx, cy = intr[i, :4]
        dist = cam.dist.copy()
        dist[free] = intr[i, 4:]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), dist

    rows = np.cumsum([0] + [2 * len(o[2]) for o in obs])
    # the Jacobian's sparsity never changes: per observation, its camera pose, its board pose, its intrinsics
    col_blocks = []
    for c, v, _, _ in obs:
        i, j = cam_index[c], board_index[v]
        cols = list(range(n_ext + 6 * j, n_ext + 6 * j + 6))
        if i > 0:
            cols = list(range(6 * (i - 1), 6 * i)) + cols
        if refine_intrinsics:
            base = n_ext + n_bp + n_intr * i
            cols += list(range(base, base + n_intr))
        col_blocks.append(np.array(cols))
    jac_rows = np.concatenate([np.repeat(np.arange(rows[k], rows[k + 1]), len(col_blocks[k])) for k in range(len(obs))])
    jac_cols = np.concatenate([np.tile(col_blocks[k], rows[k + 1] - rows[k]) for k in range(len(obs))])

    def project(x: np.ndarray, with_jacobian: bool):
        """Residuals (observed - projected) and, on request, their Jacobian's non-zeros in jac_rows order.
        Board-to-camera = camera pose composed with board pose (cv2.composeRT gives the chain rule)."""
        ext, bp, intr = unpack(x)
        res, vals = [], []
        for c, v, ids, px in obs:
            i, j = cam_index[c], board_index[v]
            rc, tc = ext[i, :3].reshape(3, 1), ext[i, 3:].reshape(3, 1)
            rb, tb = bp[j, :3].reshape(3, 1), bp[j, 3:].reshape(3, 1)
            r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(rb, tb, rc, tc)
            K, dist = intrinsics_of(i, intr)
            proj, J = cv2.projectPoints(obj[ids].reshape(-1, 1, 3), r3, t3, K, dist)
            res.append((px - proj.reshape(-1, 2)).ravel())
            if not with_jacobian:
                continue
            Jr, Jt = J[:, 0:3], J[:, 3:6]
            blocks = []
            if i > 0:
                blocks += [Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2]
            blocks += [Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1]
            if refine_intrinsics:
                blocks += [J[:, 6:10], J[:, 10 + np.array(free, int)]]
            vals.append(-np.hstack(blocks).ravel())  # residual = observed - projected
        r = np.concatenate(res)
        return (r, np.concatenate(vals)) if with_jacobian else r

    def jacobian(x: np.ndarray):
        return csr_matrix((project(x, True)[1], (jac_rows, jac_cols)), shape=(rows[-1], len(x)))

    x = robust_least_squares(lambda x: project(x, False), jacobian, x0)
    ext, bp, intr = unpack(x)
    r = project(x, False).reshape(-1, 2)
    out_cams, residuals, points, k = [], {}, {}, 0
    for c, v, ids, px in obs:
        residuals[(c, v)] = r[k:k + len(ids)]
        points[(c, v)] = px
        k += len(ids)
    for i, c in enumerate(names):
        K, dist = intrinsics_of(i, intr)
        T = T_from_rt6(ext[i])
        mine = [residuals[key] for key in residuals if key[0] == c]
        rms = float(np.sqrt((np.concatenate(mine) ** 2).sum(1).mean())) if mine else None
        out_cams.append(Camera(c, cams[c].width, cams[c].height, K, np.asarray(dist), T[:3, :3], T[:3, 3], rms_px=rms))
    boards = {v: T_from_rt6(bp[j]) for v, j in board_index.items()}
    return RigResult(out_cams, boards, residuals, points, float(np.sqrt((r**2).sum(1).mean())), tree)


# true centres whose spread off their principal line is below this fraction of the spread along it are one line
# for the alignment: centre errors of 0.1-0.5 mm a metre would turn the rig about it by half a degree or more
# (the presets: 0.16 (tiny) to 0.55 (studio))
COLLINEAR_RTOL = 1e-2


def _alignment(estimate: list[Camera], truth: dict[str, Camera]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation A and centroids (estimate, truth) of the rigid (Kabsch) alignment of the estimated camera
    centres to the true ones: the world frame is a choice, not an error.

    Centres on one line (two cameras, or a linear rig) leave the rotation about that line free; then each
    camera's optical axis and x axis are aligned too, as the points c + s R^T e_z and c + s R^T e_x with s
    the largest distance of a true centre from their centroid (the rig's size), so that a rig moved as a whole
    aligns exactly. Other rigs align on the centres alone."""
    ce = np.array([c.centre for c in estimate])
    cg = np.array([truth[c.id].centre for c in estimate])
    me, mg = ce.mean(0), cg.mean(0)
    spread = np.linalg.svd(cg - mg, compute_uv=False)
    if len(estimate) < 3 or spread[1] <= COLLINEAR_RTOL * spread[0]:
        scale = float(np.linalg.norm(cg - mg, axis=1).max()) or 1.0  # one camera: 1 m
        # rows of R are the camera axes in the world: R^T e_x = R[0], R^T e_z = R[2]
        axes_e = np.array([c.R[[0, 2]] for c in estimate])
        axes_g = np.array([truth[c.id].R[[0, 2]] for c in estimate])
        ce = np.concatenate([ce, (ce[:, None] + scale * axes_e).reshape(-1, 3)])
        cg = np.concatenate([cg, (cg[:, None] + scale * axes_g).reshape(-1, 3)])
        me, mg = ce.mean(0), cg.mean(0)
    U, _, Vt = np.linalg.svd((ce - me).T @ (cg - mg))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T, me, mg


def world_alignment(estimate: list[Camera], truth: dict[str, Camera]) -> np.ndarray:
    """T_truth_estimate: the 4x4 rigid transform taking the estimated world into the true one (the
    alignment of the camera centres, and of their axes where the centres are one line), to compare anything
    placed in the estimated world with the truth."""
    A, me, mg = _alignment(estimate, truth)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, mg - A @ me
    return T


def pose_errors(estimate: list[Camera], truth: dict[str, Camera]) -> tuple[float, float]:
    """Worst rotation (degrees) and camera-centre (mm) error after the rigid alignment (`_alignment`)."""
    A, me, mg = _alignment(estimate, truth)
    rot, trans = 0.0, 0.0
    for c in estimate:
        dR = (c.R @ A.T) @ truth[c.id].R.T
        rot = max(rot, float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
        trans = max(trans, float(np.linalg.norm(A @ (c.centre - me) + mg - truth[c.id].centre) * 1000))
    return rot, trans


def ray_error_maps(estimate: list[Camera], truth: dict[str, Camera], step: int = 10) -> dict[str, np.ndarray]:
    """Per camera, the angle (degrees) between the estimated and the true viewing ray of each pixel of a
    grid with `step` pixels spacing, after the same alignment: the error that triangulation and texture
    projection see. A principal point error that the rotation compensates (they trade off in narrow
    lenses) cancels here."""
    A, _, _ = _alignment(estimate, truth)
    maps = {}
    for c in estimate:
        u, v = np.meshgrid(np.arange(0, c.width, step, dtype=float), np.arange(0, c.height, step, dtype=float))
        q = np.stack([u.ravel(), v.ravel()], -1)
        mine = c.unproject(q) @ c.R @ A.T  # world directions, in the true frame
        true = truth[c.id].unproject(q) @ truth[c.id].R
        maps[c.id] = np.degrees(np.arccos(np.clip((mine * true).sum(1), -1, 1))).reshape(u.shape)
    return maps


def ray_errors(estimate: list[Camera], truth: dict[str, Camera], step: int = 10) -> float:
    """The worst of `ray_error_maps` over every camera."""
    return float(max(m.max() for m in ray_error_maps(estimate, truth, step).values()))


def ground_truth_errors(estimate: list[Camera], truth: dict[str, Camera]) -> dict[str, float]:
    """The calibrate stage's ground-truth metrics: worst focal (%), rotation (deg), centre (mm), ray (deg)."""
    rot, trans = pose_errors(estimate, truth)
    return {"focal_err_pct": float(max(abs(c.K[0, 0] / truth[c.id].K[0, 0] - 1) * 100 for c in estimate)),
            "rot_err_deg": rot, "trans_err_mm": trans, "ray_err_deg": ray_errors(estimate, truth)}
