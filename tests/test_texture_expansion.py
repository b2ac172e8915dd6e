"""The texture stage's alpha-expansion: against GCO, against enumeration on tiny energies, fixed nodes, non-metric terms."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stages.texture.expansion import ExpansionResult, alpha_expansion, energy, potts


def _random_unary(rng: np.random.Generator, n: int, labels: int, infeasible: float, quantum: float | None = None):
    """(n, labels) costs in [0, 10) with about `infeasible` of them inf, and at least one finite label per node."""
    unary = rng.uniform(0, 10, (n, labels))
    if quantum:
        unary = np.round(unary / quantum) * quantum
    off = rng.random((n, labels)) < infeasible
    off[np.arange(n), rng.integers(0, labels, n)] = False
    unary[off] = np.inf
    return unary


def _grid_edges(rows: int, cols: int) -> np.ndarray:
    ids = np.arange(rows * cols).reshape(rows, cols)
    return np.concatenate([np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], 1),
                           np.stack([ids[:-1].ravel(), ids[1:].ravel()], 1)])


def _random_edges(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    pairs = rng.integers(0, n, (count * 2, 2))
    pairs = np.unique(np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1), axis=0)
    return pairs[rng.permutation(len(pairs))[:count]]


def _random_metric(rng: np.random.Generator, labels: int) -> np.ndarray:
    """A random metric on the labels: shortest paths over random symmetric distances (so the triangle inequality holds)."""
    d = rng.uniform(0.5, 3.0, (labels, labels))
    d = (d + d.T) / 2
    np.fill_diagonal(d, 0)
    for k in range(labels):
        d = np.minimum(d, d[:, [k]] + d[[k], :])
    return d


def _table(weights: np.ndarray, table: np.ndarray):
    return lambda e, la, lb: weights[e] * table[la, lb]


def _feasible(unary: np.ndarray, labels: np.ndarray) -> bool:
    return bool(np.isfinite(unary[np.arange(len(labels)), labels]).all())


def _check_history(result: ExpansionResult) -> None:
    history = np.array(result.history)
    assert len(history) == result.sweeps + 1
    assert np.all(np.diff(history) <= 1e-9 * np.abs(history[1:])), history
    assert history[-1] == pytest.approx(result.energy, rel=1e-12)


def test_energy_and_potts_on_a_hand_computed_example():
    unary = np.array([[1.0, 2.0], [0.5, np.inf], [3.0, 0.25]])
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    pw = potts(np.array([2.0, 3.0, 5.0]))
    assert energy(unary, edges, pw, np.array([0, 0, 1])) == pytest.approx(1.0 + 0.5 + 0.25 + 3.0 + 5.0)
    assert energy(unary, edges, pw, np.array([1, 1, 1])) == np.inf
    np.testing.assert_array_equal(pw(np.array([0, 2]), np.array([1, 1]), np.array([1, 0])), [0.0, 5.0])
    # The optimum by enumeration: node 1 must be 0; (1, 0, 0) costs 2 + 0.5 + 3 + 2 = 7.5, (0, 0, 1) 9.75, (0, 0, 0) 4.5.
    result = alpha_expansion(unary, edges, pw)
    np.testing.assert_array_equal(result.labels, [0, 0, 0])
    assert result.energy == pytest.approx(4.5)


def test_matches_gco_on_random_potts_energies():
    """300 nodes (a 15 x 20 grid plus random long edges), 6 labels, ~40 % infeasible: within 1 % of GCO's energy."""
    pytest.importorskip("gco", reason="gco-wrapper (the dev extra) is not installed")
    from stages.texture.bench import import_gco, solve_gco

    import_gco()
    assert "int" not in vars(np) and "float" not in vars(np), "import_gco must undo gco-wrapper's numpy aliases"
    ratios = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        unary = _random_unary(rng, 300, 6, 0.4, quantum=0.01)
        edges = np.concatenate([_grid_edges(15, 20), _random_edges(rng, 300, 150)])
        weights = np.round(rng.uniform(0.5, 4.0, len(edges)), 2)
        pw = potts(weights)
        ours = alpha_expansion(unary, edges, pw)
        gco_labels, _ = solve_gco(unary, edges, weights, labels=np.argmin(unary, axis=1))
        gco_energy = energy(unary, edges, pw, gco_labels)
        assert _feasible(unary, ours.labels) and _feasible(unary, gco_labels)
        assert ours.energy == pytest.approx(energy(unary, edges, pw, ours.labels), rel=1e-12)
        assert ours.energy <= gco_energy * 1.01, (seed, ours.energy, gco_energy)
        assert ours.truncated == 0 and ours.moves > 0
        _check_history(ours)
        ratios.append(ours.energy / gco_energy)
    assert np.mean(ratios) <= 1.002, ratios


@pytest.mark.parametrize("kind", ["potts", "metric"])
def test_is_a_local_minimum_of_every_expansion_move(kind):
    """6 nodes, 3 labels: no subset of nodes switching to any alpha lowers the energy (checked by enumeration)."""
    subsets = np.array(list(itertools.product([False, True], repeat=6)))
    for seed in range(25):
        rng = np.random.default_rng(100 + seed)
        unary = _random_unary(rng, 6, 3, 0.3)
        edges = _random_edges(rng, 6, 9)
        weights = rng.uniform(0.5, 6.0, len(edges))
        pw = potts(weights) if kind == "potts" else _table(weights, _random_metric(rng, 3))
        start = np.array([rng.choice(np.flatnonzero(np.isfinite(row))) for row in unary])
        result = alpha_expansion(unary, edges, pw, labels=start, tolerance=0.0, max_sweeps=100)
        assert result.sweeps < 100
        assert _feasible(unary, result.labels)
        assert result.energy <= energy(unary, edges, pw, start) + 1e-12
        assert result.history[0] == pytest.approx(energy(unary, edges, pw, start))
        assert result.truncated == 0  # metric terms give submodular moves
        _check_history(result)
        for alpha in range(3):
            for subset in subsets:
                moved = np.where(subset, alpha, result.labels)
                assert energy(unary, edges, pw, moved) >= result.energy - 1e-9, (seed, alpha, subset)
        # Alpha-expansion's bound for Potts (Boykov, Veksler, Zabih 2001): within twice the optimum.
        every = np.array(list(itertools.product(range(3), repeat=6)))
        best = min(energy(unary, edges, pw, lab) for lab in every)
        assert result.energy <= 2 * best + 1e-9
        assert result.energy >= best - 1e-9


def test_fixed_nodes_keep_their_labels_and_still_pull_their_neighbours():
    rng = np.random.default_rng(7)
    unary = _random_unary(rng, 300, 6, 0.4)
    edges = np.concatenate([_grid_edges(15, 20), _random_edges(rng, 300, 100)])
    pw = potts(rng.uniform(1.0, 4.0, len(edges)))
    start = np.array([rng.choice(np.flatnonzero(np.isfinite(row))) for row in unary])
    fixed = rng.random(300) < 0.3
    result = alpha_expansion(unary, edges, pw, labels=start, fixed=fixed)
    np.testing.assert_array_equal(result.labels[fixed], start[fixed])
    assert (result.labels[~fixed] != start[~fixed]).any()
    assert _feasible(unary, result.labels) and result.energy < energy(unary, edges, pw, start)
    _check_history(result)
    # Node 0 is fixed on label 1 although it prefers 0; its strong edge pulls free node 1 over to label 1 as well.
    unary2 = np.array([[0.0, 1.0], [0.0, 0.5]])
    edge2 = np.array([[0, 1]])
    alone = alpha_expansion(unary2, edge2, potts(np.array([10.0])))
    np.testing.assert_array_equal(alone.labels, [0, 0])
    pinned = alpha_expansion(unary2, edge2, potts(np.array([10.0])), labels=np.array([1, 0]),
                             fixed=np.array([True, False]))
    np.testing.assert_array_equal(pinned.labels, [1, 1])
    assert pinned.energy == pytest.approx(1.5)


def test_rejects_nodes_without_a_feasible_label():
    unary = np.array([[1.0, np.inf], [np.inf, np.inf], [0.0, 2.0], [np.inf, np.inf]])
    with pytest.raises(ValueError, match=r"\b2 node"):
        alpha_expansion(unary, np.array([[0, 2]]), potts(np.ones(1)))
    with pytest.raises(ValueError, match="fixed"):
        alpha_expansion(unary[[0, 2]], np.array([[0, 1]]), potts(np.ones(1)), labels=np.array([1, 0]),
                        fixed=np.array([True, False]))
    with pytest.raises(ValueError, match="NaN"):
        alpha_expansion(np.array([[np.nan, 1.0]]), np.zeros((0, 2), int), potts(np.ones(0)))


def test_move_graphs_hold_only_candidate_nodes_and_finite_non_negative_capacities(monkeypatch):
    """Each graph has one node per free, alpha-feasible node not yet on alpha; maxflow never sees inf or a negative."""
    import maxflow

    import stages.texture.expansion as expansion

    graphs: list[dict] = []

    class Recording(maxflow.GraphFloat):
        def add_nodes(self, n):
            graphs.append({"nodes": n, "caps": []})
            return super().add_nodes(n)

        def add_grid_tedges(self, ids, source, sink):
            graphs[-1]["caps"] += [np.asarray(source), np.asarray(sink)]
            return super().add_grid_tedges(ids, source, sink)

        def add_edges(self, i, j, cap, rev):
            graphs[-1]["caps"] += [np.asarray(cap), np.asarray(rev)]
            return super().add_edges(i, j, cap, rev)

    monkeypatch.setattr(expansion, "maxflow", type("Shim", (), {"Graph": {float: Recording}}))
    rng = np.random.default_rng(2)
    unary = _random_unary(rng, 200, 5, 0.5)
    edges = _grid_edges(10, 20)
    fixed = rng.random(200) < 0.25
    squared = np.subtract.outer(np.arange(5), np.arange(5)) ** 2.0
    for pw in (potts(rng.uniform(0.5, 3, len(edges))), _table(np.full(len(edges), 0.7), squared)):
        graphs.clear()
        result = alpha_expansion(unary, edges, pw, fixed=fixed)
        start = np.argmin(unary, axis=1)
        assert graphs[0]["nodes"] == np.count_nonzero(~fixed & np.isfinite(unary[:, 0]) & (start != 0))
        assert len(graphs) >= 5
        for graph in graphs:
            caps = np.concatenate(graph["caps"])
            assert np.isfinite(caps).all() and (caps >= 0).all()
        assert _feasible(unary, result.labels)


def test_free_infeasible_start_labels_are_repaired():
    unary = np.array([[np.inf, 1.0, 2.0], [0.5, np.inf, 0.0]])
    result = alpha_expansion(unary, np.array([[0, 1]]), potts(np.array([0.1])), labels=np.array([0, 1]))
    assert _feasible(unary, result.labels) and np.isfinite(result.history[0])


def _chain_optimum(unary: np.ndarray, cost: np.ndarray) -> float:
    """The exact minimum of a chain energy sum_i U[i, l_i] + sum_i cost[l_i, l_{i+1}] (dynamic programming)."""
    best = unary[0]
    for row in unary[1:]:
        best = row + np.min(best[:, None] + cost, axis=0)
    return float(best.min())


def test_non_metric_squared_difference_on_a_chain():
    """V = w (l_a - l_b)^2 is no metric: moves get truncated, yet the result is valid and never worse than the start."""
    for seed in range(4):
        rng = np.random.default_rng(seed)
        n, labels = 60, 7
        unary = _random_unary(rng, n, labels, 0.3)
        edges = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
        squared = (np.arange(labels)[:, None] - np.arange(labels)[None, :]) ** 2.0
        w = 0.4
        pw = _table(np.full(n - 1, w), squared)
        result = alpha_expansion(unary, edges, pw)
        start = energy(unary, edges, pw, np.argmin(unary, axis=1))
        assert result.truncated > 0
        assert _feasible(unary, result.labels) and result.labels.min() >= 0 and result.labels.max() < labels
        assert result.energy < start
        assert result.energy == pytest.approx(energy(unary, edges, pw, result.labels), rel=1e-12)
        assert result.energy >= _chain_optimum(unary, w * squared) - 1e-9
        _check_history(result)


def test_history_is_non_increasing_in_either_order():
    rng = np.random.default_rng(11)
    unary = _random_unary(rng, 400, 8, 0.5)
    edges = np.concatenate([_grid_edges(20, 20), _random_edges(rng, 400, 200)])
    weights = rng.uniform(0.5, 5.0, len(edges))
    for pw in (potts(weights), _table(weights, _random_metric(rng, 8)),
               _table(weights, np.abs(np.subtract.outer(np.arange(8), np.arange(8))) ** 1.5)):
        for order in ("sequential", "random"):
            result = alpha_expansion(unary, edges, pw, order=order, seed=3, tolerance=0.0, max_sweeps=30)
            _check_history(result)
            assert result.sweeps >= 2 and result.history[-1] < result.history[0]
            assert _feasible(unary, result.labels)


def test_large_energies_give_the_same_labelling():
    """Scaling every cost by 1e9 changes nothing: capacities stay finite and the gains are summed term by term."""
    rng = np.random.default_rng(5)
    unary = _random_unary(rng, 300, 6, 0.4)
    edges = np.concatenate([_grid_edges(15, 20), _random_edges(rng, 300, 100)])
    weights = rng.uniform(0.5, 4.0, len(edges))
    small = alpha_expansion(unary, edges, potts(weights))
    big = alpha_expansion(unary * 1e9, edges, potts(weights * 1e9))
    np.testing.assert_array_equal(big.labels, small.labels)
    assert big.energy == pytest.approx(small.energy * 1e9, rel=1e-9)
    # The general path (a plain callable) agrees with the Potts shortcut.
    general = alpha_expansion(unary, edges, lambda e, la, lb: weights[e] * (la != lb))
    np.testing.assert_array_equal(general.labels, small.labels)


def test_benchmark_runs_on_one_frame(monkeypatch):
    from pipeline.benchmarks import BENCHMARKS
    from stages.texture import bench

    monkeypatch.setenv("FACESTUDIO_BENCH_FRAMES", "1")
    assert BENCHMARKS["texture_expansion"] is bench.texture_expansion_benchmarks
    unary, edges, weights = bench.synthetic_energy(1)
    seen = np.isfinite(unary).sum(axis=1)
    assert unary.shape == (3200, 12) and len(edges) == 4720 and seen.min() >= 3 and seen.max() <= 5
    results = {r["name"]: r for r in bench.texture_expansion_benchmarks()}
    assert results["texture_expansion.seconds.frames1"]["value"] > 0
    assert results["texture_expansion.peak_mb.frames1"]["value"] > 0
    if "texture_expansion.energy_ratio.frames1" in results:
        assert results["texture_expansion.energy_ratio.frames1"]["value"] <= 1.01


def test_potts_closed_form_makes_the_same_moves_as_the_general_terms():
    """potts() takes its closed form (arcs of w each way where the ends agree); the same energy given as a plain
    function goes through the general B + C - A - D terms. Random weights leave no ties, so every move's cut, and
    the labelling found, must be the same."""
    rng = np.random.default_rng(7)
    unary = _random_unary(rng, 900, 5, 0.4)
    edges = _grid_edges(30, 30)
    weights = rng.uniform(0.2, 3.0, len(edges))
    closed = alpha_expansion(unary, edges, potts(weights))
    general = alpha_expansion(unary, edges, _table(weights, 1 - np.eye(5)))
    assert closed.moves == general.moves > 5
    np.testing.assert_array_equal(closed.labels, general.labels)
    assert closed.energy == pytest.approx(general.energy, rel=1e-12)
    assert closed.history == pytest.approx(general.history, rel=1e-12)
