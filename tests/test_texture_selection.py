"""The labelling of Eq. 5: triangle adjacency, windows that bound memory without losing the temporal term,
and the temporal term's effect on flicker."""

from __future__ import annotations

import numpy as np

from stages.texture.selection import FrameTerms, Weights, adjacency, label_change_frac, solve_take


def _grid(n: int) -> np.ndarray:
    q = np.arange((n + 1) * (n + 1)).reshape(n + 1, n + 1)
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, 1:].ravel(), q[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def test_adjacency_pairs_the_triangles_of_each_shared_edge():
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    pairs, shared = adjacency(faces)
    assert sorted(pairs[0].tolist()) == [0, 1] and shared.tolist() == [[0, 2]] and len(pairs) == 1
    faces = _grid(5)
    pairs, shared = adjacency(faces)
    assert len(pairs) == 3 * 5 * 5 - 2 * 5  # interior edges of a 5 x 5 quad grid cut into 50 triangles
    for (i, j), (u, v) in zip(pairs, shared):
        assert {u, v} <= set(faces[i]) & set(faces[j])


def _noisy_take(frames: int, n: int, cameras: int, seed: int):
    """Costs that drift slowly plus per-frame noise (the flicker the temporal term removes), 30 % infeasible."""
    rng = np.random.default_rng(seed)
    faces = _grid(n)
    F = len(faces)
    base = rng.uniform(0, 1, (F, cameras))
    infeasible = rng.uniform(size=(F, cameras)) < 0.3
    infeasible[np.arange(F), rng.integers(0, cameras, F)] = False
    colour = rng.uniform(0, 0.05, (len(adjacency(faces)[0]), cameras, 3)).astype(np.float32)
    terms = []
    for t in range(frames):
        cost = base + 0.15 * rng.normal(size=(F, cameras)) + 0.01 * t
        terms.append(FrameTerms(np.where(infeasible, np.inf, cost), colour, np.ones((F, cameras))))
    return faces, terms


def test_windows_keep_the_temporal_term_and_cost_little_energy():
    faces, terms = _noisy_take(24, 6, 5, 1)
    pairs, _ = adjacency(faces)
    weights = Weights(2.0, 0.1, 0.4)
    whole = solve_take(lambda k: terms[k], len(terms), pairs, weights, window=24)
    windowed = solve_take(lambda k: terms[k], len(terms), pairs, weights, window=6)
    assert len(windowed.history) == 4 and len(whole.history) == 1
    # windows fix the overlap frame's labels: a little worse than the joint solve, never much
    assert windowed.energy["total"] <= 1.03 * whole.energy["total"]
    assert windowed.energy["temporal"] > 0  # changes across the window boundaries are counted
    free = solve_take(lambda k: terms[k], len(terms), pairs, weights, window=6, temporal=False)
    argmin = solve_take(lambda k: terms[k], len(terms), pairs, weights, window=6, method="argmin")
    changes = [label_change_frac(s.labels) for s in (windowed, free, argmin)]
    assert changes[0] < 0.5 * min(changes[1], changes[2])
    for s in (windowed, free, argmin):
        chosen = np.take_along_axis(np.stack([t.cost for t in terms]), s.labels[..., None].astype(np.int64), 2)
        assert np.isfinite(chosen).all()  # never an infeasible camera


def test_data_energy_of_argmin_is_the_lowest_possible():
    faces, terms = _noisy_take(5, 4, 4, 2)
    pairs, _ = adjacency(faces)
    argmin = solve_take(lambda k: terms[k], 5, pairs, Weights(1.0, 0.1, 0.3), window=5, method="argmin")
    best = sum(float(np.min(t.cost, axis=1).sum()) for t in terms)
    assert abs(argmin.energy["data"] - best) < 1e-9
    solved = solve_take(lambda k: terms[k], 5, pairs, Weights(1.0, 0.1, 0.3), window=5)
    assert solved.energy["total"] <= argmin.energy["total"] + 1e-9
