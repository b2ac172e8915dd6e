"""Texture benchmarks: our alpha-expansion (expansion.py) beside GCO's (gco-wrapper) on the same synthetic energies.

The energies are shaped like the texture stage's camera selection: a triangle mesh's face adjacency (a regular grid
of 2 x 40 x 40 triangles per frame), 12 cameras each seeing spatially coherent patches (3 to 5 feasible cameras per
triangle, the rest inf), data costs from smooth noise, Potts spatial weights across triangle edges and temporal Potts
edges linking each triangle to itself in the next frame. Frame counts come from FACESTUDIO_BENCH_FRAMES (a comma
list, default "1,10,100"). Costs are quantised to 1/GCO_SCALE, so GCO's integer energy is exactly GCO_SCALE times
ours and both solvers minimise the identical energy; GCO's labelling is scored with our energy().
"""

from __future__ import annotations

import os
import time
import tracemalloc
from collections.abc import Callable
from functools import partial
from types import ModuleType
from typing import Any

import numpy as np

from pipeline.benchmarks import Result, benchmark

from .expansion import alpha_expansion, energy, potts

GCO_SCALE = 100                 # float cost -> GCO's int32 cost
GCO_INFEASIBLE = 10_000_000     # GCO_MAX_ENERGYTERM: GCO aborts the process on a larger data cost
GRID = 40                       # squares per side: 2 * GRID**2 triangles per frame
CAMERAS = 12


def import_gco() -> ModuleType:
    """gco-wrapper's module, without the aliases np.int = int, np.float = float it sets on numpy when first imported.

    pygco reads them once, into its type lists, at import; numpy 2 has neither name (and np.bool is its own type),
    so the rest of the process should not see them.
    """
    import gco

    for name, alias in (("int", int), ("float", float), ("bool", bool)):
        if vars(np).get(name) is alias:
            delattr(np, name)
    return gco


def solve_gco(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, labels: np.ndarray | None = None,
              scale: float = GCO_SCALE, n_iter: int = -1) -> tuple[np.ndarray, float]:
    """GCO's alpha-expansion on the Potts energy (unary, edges, weights) scaled to integers; (labels, seconds).

    The GCO class is driven directly, not gco.cut_general_graph: that casts inf (an infeasible label) to int32's
    minimum, the cheapest cost there is. seconds covers GCO's set-up and expansion, not the per-site Python loop that
    sets the start labels (gco-wrapper has no call for all sites at once).
    """
    gco = import_gco()
    finite = np.isfinite(unary)
    if np.abs(unary[finite]).max(initial=0.0) * scale >= GCO_INFEASIBLE / 100:
        raise ValueError("unary costs too large for GCO's int32 terms at this scale")
    data = np.where(finite, np.rint(np.where(finite, unary, 0.0) * scale), GCO_INFEASIBLE).astype(np.intc)
    pairs = np.sort(np.asarray(edges), axis=1)  # GCO ignores an edge whose first site is not the smaller
    n_sites, n_labels = unary.shape
    g = gco.GCO()
    t0 = time.perf_counter()
    g.create_general_graph(n_sites, n_labels, False)
    g.set_data_cost(data)
    g.set_all_neighbors(pairs[:, 0], pairs[:, 1], np.rint(np.asarray(weights) * scale).astype(np.intc))
    g.set_smooth_cost((1 - np.eye(n_labels)).astype(np.intc))
    setup = time.perf_counter() - t0
    if labels is not None:
        for site, label in enumerate(np.asarray(labels).tolist()):
            g.init_label_at_site(site, label)
    t0 = time.perf_counter()
    g.expansion(n_iter)
    out = g.get_labels().astype(np.intp)
    seconds = setup + time.perf_counter() - t0
    g.destroy_graph()
    return out, seconds


def _smooth_noise(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, t: np.ndarray, fields: int,
                  waves: int = 4) -> np.ndarray:
    """(len(u), fields) smooth random fields in [-1, 1]: a few random plane waves over (u, v) drifting slowly in t."""
    freq = rng.uniform(1.0, 4.0, (fields, waves, 2)) * np.pi
    drift = rng.uniform(-0.05, 0.05, (fields, waves))
    phase = rng.uniform(0, 2 * np.pi, (fields, waves))
    out = np.zeros((len(u), fields))
    for k in range(waves):  # a loop over a handful of waves, each a whole-array expression
        out += np.sin(u[:, None] * freq[:, k, 0] + v[:, None] * freq[:, k, 1] + t[:, None] * drift[:, k] + phase[:, k])
    return out / waves


def synthetic_energy(frames: int, grid: int = GRID, cameras: int = CAMERAS, seed: int = 0,
                     spatial: float = 1.0, temporal: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unary (N, cameras), edges (E, 2), Potts weights (E,)) for `frames` frames of a 2 * grid**2 triangle mesh.

    Node f * T + t is triangle t of frame f. Triangle 2s is the lower-left half of square s, 2s + 1 the upper-right.
    Costs are multiples of 1 / GCO_SCALE.
    """
    rng = np.random.default_rng(seed)
    sq = np.arange(grid * grid)
    row, col = sq // grid, sq % grid
    tri = len(sq) * 2
    # Triangle centroids in [0, 1]^2 (lower-left: 1/3 of the way in, upper-right: 2/3).
    off = np.array([1 / 3, 2 / 3])
    cu = ((col[:, None] + off) / grid).ravel()
    cv = ((row[:, None] + off) / grid).ravel()
    # Face adjacency: the diagonal inside a square, upper-right with the right neighbour's lower-left, and with the
    # lower-left of the square below.
    right = sq[col < grid - 1]
    below = sq[row < grid - 1]
    spatial_edges = np.concatenate([np.stack([2 * sq, 2 * sq + 1], 1), np.stack([2 * right + 1, 2 * (right + 1)], 1),
                                    np.stack([2 * below + 1, 2 * (below + grid)], 1)])
    f = np.repeat(np.arange(frames), tri)
    u, v = np.tile(cu, frames), np.tile(cv, frames)
    # Cameras on a 4 x 3 layout over the face, each drifting on a small circle as the head moves; a triangle sees its
    # 3 to 5 nearest (the count a smooth field too), so visibility comes in coherent patches.
    grid_c = np.stack(np.meshgrid(np.linspace(0.1, 0.9, 4), np.linspace(0.15, 0.85, 3)), -1).reshape(-1, 2)[:cameras]
    phase = rng.uniform(0, 2 * np.pi, cameras)
    ang = f[:, None] * (2 * np.pi / 60) + phase
    du = u[:, None] - (grid_c[:, 0] + 0.06 * np.cos(ang))
    dv = v[:, None] - (grid_c[:, 1] + 0.06 * np.sin(ang))
    noise = _smooth_noise(rng, u, v, f.astype(float), cameras + 2)
    dist = np.sqrt(du ** 2 + dv ** 2) + 0.08 * noise[:, :cameras]
    seen = np.clip(np.rint(4 + 1.4 * noise[:, cameras]), 3, 5).astype(int)
    rank = np.argsort(np.argsort(dist, axis=1), axis=1)
    cost = 1 + 6 * dist + 1.5 * noise[:, :cameras] + rng.uniform(0, 2.0, dist.shape)
    unary = np.where(rank < seen[:, None], np.round(cost * GCO_SCALE) / GCO_SCALE, np.inf)
    # Edges: every frame's spatial ones, then triangle t of frame f to itself in frame f + 1.
    base = np.arange(frames)[:, None, None] * tri
    s_edges = (spatial_edges[None] + base).reshape(-1, 2)
    t_from = np.arange((frames - 1) * tri)
    edges = np.concatenate([s_edges, np.stack([t_from, t_from + tri], 1)]).astype(np.intp)
    w_s = spatial * (1 + 0.4 * noise[s_edges[:, 0], cameras + 1])
    weights = np.concatenate([w_s, np.full(len(t_from), temporal)])
    return unary, edges, np.round(weights * GCO_SCALE) / GCO_SCALE


def _peak_mib(fn: Callable[[], Any]) -> tuple[Any, float]:
    """(fn(), the peak of Python's and numpy's traced allocations in MiB while it ran).

    tracemalloc sees every numpy array but not maxflow's C++ graph (at most about 48 bytes a node and 64 an edge of
    one move). RSS is no substitute here: after the timed run, glibc keeps the freed pages and a second run grows none.
    """
    tracemalloc.start()
    try:
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak / 2 ** 20


def bench_frames() -> list[int]:
    return [int(x) for x in os.environ.get("FACESTUDIO_BENCH_FRAMES", "1,10,100").split(",") if x.strip()]


@benchmark("texture_expansion")
def texture_expansion_benchmarks() -> list[Result]:
    try:
        import_gco()
        have_gco = True
    except ImportError:
        have_gco = False
    results: list[Result] = []
    for frames in bench_frames():
        unary, edges, weights = synthetic_energy(frames)
        pw = potts(weights)
        start = np.argmin(unary, axis=1)
        size = {"frames": frames, "nodes": len(unary), "edges": len(edges), "labels": unary.shape[1],
                "start_energy": energy(unary, edges, pw, start)}
        # The best of a few runs on small sizes: the machine is shared, and a single 15 ms run is mostly noise.
        repeats = 3 if len(unary) <= 400_000 else 1
        ours_s = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            ours = alpha_expansion(unary, edges, pw, labels=start)
            ours_s = min(ours_s, time.perf_counter() - t0)
        _, traced_mb = _peak_mib(partial(alpha_expansion, unary, edges, pw, labels=start))
        mine = {"energy": ours.energy, "seconds": ours_s, "sweeps": ours.sweeps, "moves": ours.moves,
                "truncated": ours.truncated}
        results.append({"name": f"texture_expansion.seconds.frames{frames}", "value": ours_s, "unit": "s",
                        "details": {**size, **mine, "runs": repeats, "note": "the best of `runs` solves"}})
        results.append({"name": f"texture_expansion.peak_mb.frames{frames}", "value": traced_mb, "unit": "MiB",
                        "details": {"mb_per_frame": traced_mb / frames, "input_mb": (unary.nbytes + edges.nbytes) / 2 ** 20,
                                    "note": "tracemalloc peak of one solve (numpy and Python; not maxflow's C++ graph)"}})
        if not have_gco:
            continue
        gco_s = np.inf
        for _ in range(repeats):
            gco_labels, seconds = solve_gco(unary, edges, weights, labels=start)
            gco_s = min(gco_s, seconds)
        gco_e = energy(unary, edges, pw, gco_labels)
        theirs = {"gco_energy": gco_e, "gco_seconds": gco_s, "ours_energy": ours.energy, "ours_seconds": ours_s}
        results.append({"name": f"texture_expansion.energy_ratio.frames{frames}", "value": ours.energy / gco_e,
                        "unit": "ratio", "target": "<= 1.01", "details": {**size, **theirs}})
        results.append({"name": f"texture_expansion.time_ratio.frames{frames}", "value": ours_s / gco_s,
                        "unit": "ratio", "target": "<= 2 (goal 0.5)",
                        "details": {**size, **theirs, "runs": repeats,
                                    "note": "the best of `runs` solves each; GCO's time leaves out gco-wrapper's per-site "
                                            "start-label loop; both start from the cheapest feasible labels"}})
    return results
