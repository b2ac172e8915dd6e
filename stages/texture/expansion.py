"""Alpha-expansion for multi-label MRF energies, vectorised on PyMaxflow's min-cuts (pure numpy + maxflow, no I/O).

The texture stage picks a source camera per mesh triangle per frame (Paier et al. 2021, Eq. 5: a data term per
triangle and camera, a spatial smoothness term across triangle edges and a temporal one linking a triangle to
itself in the next frame), an energy

    E(l) = sum_i U[i, l_i] + sum_e V(e, l_{a_e}, l_{b_e}),   nodes i in 0..N-1, labels 0..L-1, edges e = (a_e, b_e).

U[i, l] = np.inf marks a camera that does not see triangle i; such a label is never chosen.

Each expansion move on a label alpha is a binary problem, x_i = 1 meaning "node i switches to alpha"
(Boykov, Veksler, Zabih 2001). For an edge with both ends free, the move's pairwise table is
A = V(l_a, l_b), B = V(l_a, alpha), C = V(alpha, l_b), D = V(alpha, alpha), reparametrised after Kolmogorov &
Zabih 2004 as

    E(x_a, x_b) = A + (C - A) x_a + (D - C) x_b + (B + C - A - D) (1 - x_a) x_b,

a t-link per node and one arc a -> b of capacity B + C - A - D, which a min-cut needs non-negative (the term is
submodular). Metrics (Potts included) always are; where a term is not, it is truncated in the spirit of
Rother et al. 2005 ("Digital tapestry"): A (the cost of the current labelling) is kept and B and C are raised by
half the deficit each, so the truncated move energy is an upper bound of the true one that equals it at x = 0,
and a move found on it can never raise the true energy. The solver counts those terms (ExpansionResult.truncated)
and accepts a move only if the true energy, from the untruncated V, goes down. A Potts term w [l_a != l_b] has a
closed form with fewer t-links: where the two ends agree it is w [x_a != x_b], an arc of w each way and nothing on
the nodes; where they differ, an arc a -> b of w and -w on b's switching.

A graph is built only over the free nodes where alpha is feasible and that are not labelled alpha already; every
other node is a constant, and an edge from a graph node to a constant becomes a unary term of the graph node.
All graph construction is numpy on whole arrays (PyMaxflow's add_grid_tedges / add_edges / get_grid_segments);
the only Python loops are over sweeps and labels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import maxflow
import numpy as np

# (edge ids, labels at a, labels at b) -> costs, all 1-D arrays of one length; must be vectorised and finite.
Pairwise = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

# A truncation is counted only where the deficit B + C - A - D < 0 is more than rounding (metrics computed in floats
# can miss the triangle inequality by an ulp); the arc capacity is clamped at zero either way.
_SUBMODULAR_RTOL = 1e-12


@dataclass
class ExpansionResult:
    labels: np.ndarray                      # (N,) int: the labelling found
    energy: float                           # its energy
    history: list[float] = field(default_factory=list)  # energy after each sweep; history[0] is the start labelling's
    sweeps: int = 0                         # sweeps over the labels that were run
    truncated: int = 0                      # pairwise terms changed to make an expansion move submodular (all moves)
    moves: int = 0                          # expansion moves that lowered the energy


class _Potts:
    """w_e * [l_a != l_b]; a class, not a closure, so that alpha_expansion can see the weights and skip the calls."""

    def __init__(self, weights: np.ndarray) -> None:
        self.weights = np.asarray(weights, dtype=np.float64).reshape(-1)

    def __call__(self, e: np.ndarray, la: np.ndarray, lb: np.ndarray) -> np.ndarray:
        return self.weights[e] * (la != lb)


def potts(weights: np.ndarray) -> Pairwise:
    """The Potts pairwise term w_e * [l_a != l_b] over edges with weights `weights` (E,)."""
    return _Potts(weights)


def energy(unary: np.ndarray, edges: np.ndarray, pairwise: Pairwise, labels: np.ndarray) -> float:
    """E(labels): the unary costs of the chosen labels plus every edge's pairwise cost (np.inf if a label is infeasible)."""
    unary = np.asarray(unary, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    labels = np.asarray(labels, dtype=np.intp)
    data = unary[np.arange(len(labels)), labels]
    smooth = np.asarray(pairwise(np.arange(len(edges)), labels[edges[:, 0]], labels[edges[:, 1]]), dtype=np.float64)
    return float(data.sum() + smooth.sum())


def alpha_expansion(unary: np.ndarray, edges: np.ndarray, pairwise: Pairwise, labels: np.ndarray | None = None,
                    fixed: np.ndarray | None = None, max_sweeps: int = 10, tolerance: float = 1e-6,
                    order: Literal["sequential", "random"] = "sequential", seed: int = 0) -> ExpansionResult:
    """Minimise E by alpha-expansion sweeps, from `labels` (default: each node's cheapest feasible label).

    unary (N, L), np.inf where a label is infeasible; edges (E, 2) node pairs (no self-loops); pairwise as Pairwise.
    fixed (N,) bool: nodes that keep their labels (an overlapping temporal window's shared frames); they still act
    on their free neighbours through the pairwise terms. A free start label that is infeasible is replaced by the
    node's cheapest feasible one. Sweeps stop once one lowers the energy by no more than tolerance * |energy|, or
    after max_sweeps. order "random" shuffles the labels of each sweep (numpy Generator seeded with `seed`).
    """
    unary = np.asarray(unary, dtype=np.float64)
    if unary.ndim != 2:
        raise ValueError(f"unary must be (N, L), got shape {unary.shape}")
    n_nodes, n_labels = unary.shape
    edges = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    if np.isnan(unary).any() or np.isneginf(unary).any():
        raise ValueError("unary costs must be finite or +inf (infeasible); NaN and -inf are not energies")
    feasible = np.isfinite(unary)
    hopeless = int(np.count_nonzero(~feasible.any(axis=1)))
    if hopeless:
        raise ValueError(f"{hopeless} node(s) have no feasible label (every unary cost is inf)")
    if len(edges) and (edges.min() < 0 or edges.max() >= n_nodes):
        raise ValueError(f"edges index nodes outside 0..{n_nodes - 1}")
    if np.any(edges[:, 0] == edges[:, 1]):
        raise ValueError("edges must join two different nodes (a self-loop is a unary term)")
    if order not in ("sequential", "random"):
        raise ValueError(f"order must be 'sequential' or 'random', got {order!r}")
    free = np.ones(n_nodes, bool) if fixed is None else ~np.asarray(fixed, dtype=bool).reshape(n_nodes)

    # The cheapest feasible label per node: argmin sees inf as the largest value, and every node has a finite one.
    cheapest = np.argmin(unary, axis=1) if n_nodes else np.zeros(0, np.intp)
    if labels is None:
        lab = cheapest.astype(np.intp)
    else:
        lab = np.asarray(labels, dtype=np.intp).reshape(n_nodes).copy()
        if len(lab) and (lab.min() < 0 or lab.max() >= n_labels):
            raise ValueError(f"labels must lie in 0..{n_labels - 1}")
        bad = ~feasible[np.arange(n_nodes), lab]
        if np.any(bad & ~free):
            raise ValueError(f"{int(np.count_nonzero(bad & ~free))} fixed node(s) hold an infeasible label")
        lab[bad] = cheapest[bad]  # a free node starts feasible, so every move graph stays finite

    a, b = edges[:, 0], edges[:, 1]
    all_edges = np.arange(len(edges))
    # Per-term caches of the current labelling: a move's energy change is then exact over the terms it touches, which
    # large energies need (a difference of two totals near 1e12 loses the small gains a late sweep makes).
    cur_unary = unary[np.arange(n_nodes), lab]
    cur_pair = _costs(pairwise, all_edges, lab[a], lab[b])
    total = float(cur_unary.sum() + cur_pair.sum())
    result = ExpansionResult(labels=lab, energy=total, history=[total])
    potts_w = pairwise.weights if isinstance(pairwise, _Potts) and len(pairwise.weights) == len(edges) else None
    if potts_w is not None and not (np.isfinite(potts_w).all() and (potts_w >= 0).all()):
        potts_w = None  # negative (repulsive) Potts weights are not submodular: the general path truncates them
    state = _State(unary, feasible, free, lab, a, b, pairwise, cur_unary, cur_pair, _incidence(a, b, n_nodes), result,
                   maxflow.Graph[float](), potts_w)

    rng = np.random.default_rng(seed)
    candidates = np.flatnonzero((feasible & free[:, None]).any(axis=0))  # labels some free node may take
    failed_at = np.full(n_labels, -1)  # result.moves when alpha's last expansion found nothing
    for _ in range(max_sweeps):
        start = total
        for alpha in (rng.permutation(candidates) if order == "random" else candidates):
            alpha = int(alpha)
            if failed_at[alpha] == result.moves:
                continue  # nothing moved since: the same graph, the same cut, again no gain
            if state.expand(alpha):
                total = float(cur_unary.sum() + cur_pair.sum())  # the exact energy, summed afresh from its terms
            else:
                failed_at[alpha] = result.moves
        result.sweeps += 1
        result.history.append(total)
        if start - total <= tolerance * abs(total):
            break
    result.labels, result.energy = lab, total
    return result


def _incidence(a: np.ndarray, b: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR node -> incident edges: (ptr (N + 1,), edge ids, True where the node is the edge's a end)."""
    ends = np.concatenate([a, b])
    order = np.argsort(ends, kind="stable")
    ptr = np.zeros(n_nodes + 1, np.intp)
    np.cumsum(np.bincount(ends, minlength=n_nodes), out=ptr[1:])
    return ptr, order % max(len(a), 1), order < len(a)


def _costs(pairwise: Pairwise, e: np.ndarray, la: np.ndarray, lb: np.ndarray) -> np.ndarray:
    """Pairwise costs as float64, checked finite: an inf cost would reach maxflow's capacities."""
    out = np.asarray(pairwise(e, la, lb), dtype=np.float64)
    if out.shape != e.shape:
        out = np.broadcast_to(out, e.shape).astype(np.float64)
    if not np.isfinite(out).all():
        raise ValueError("pairwise returned a non-finite cost; model hard constraints as inf unary costs instead")
    return out


@dataclass
class _State:
    """The problem and the current labelling with its per-term costs, updated in place by each accepted move."""

    unary: np.ndarray
    feasible: np.ndarray
    free: np.ndarray
    lab: np.ndarray
    a: np.ndarray
    b: np.ndarray
    pairwise: Pairwise
    cur_unary: np.ndarray
    cur_pair: np.ndarray
    incidence: tuple[np.ndarray, np.ndarray, np.ndarray]
    result: ExpansionResult
    graph: maxflow.GraphFloat  # every move's min-cut graph, reset per move: its buffers stay allocated
    potts_w: np.ndarray | None = None   # the weights when pairwise is potts() with w >= 0: its move terms in closed form

    def expand(self, alpha: int) -> bool:
        """One expansion move on alpha; True if it was taken (it lowered the true energy)."""
        lab, a, b, cur_pair = self.lab, self.a, self.b, self.cur_pair
        active = self.free & self.feasible[:, alpha] & (lab != alpha)
        nodes = np.flatnonzero(active)
        n = len(nodes)
        if n == 0:
            return False
        gid = np.zeros(len(lab), np.intp)     # node -> id in this move's graph (meaningful on active nodes only)
        gid[nodes] = np.arange(n)
        in_a, in_b = active[a], active[b]
        e_both = np.flatnonzero(in_a & in_b)
        e_a = np.flatnonzero(in_a > in_b)     # a in the graph, b a constant
        e_b = np.flatnonzero(in_a < in_b)
        a_both, b_both = a[e_both], b[e_both]
        ga, gb = gid[a_both], gid[b_both]
        cap, rcap, on, gain, c_a, b_b = self._terms(alpha, e_both, a_both, b_both, ga, gb, e_a, e_b)
        # delta_i = cost(x_i = 1) - cost(x_i = 0), gathered in one bincount over every term that lands on a node.
        where = np.concatenate([gid[a[e_a]], gid[b[e_b]], on])
        what = np.concatenate([c_a - cur_pair[e_a], b_b - cur_pair[e_b], gain])
        delta = self.unary[nodes, alpha] - self.cur_unary[nodes] + np.bincount(where, what, minlength=n)

        g = self.graph
        g.reset()  # a fresh graph per move would page-fault its buffers in again each time
        ids = g.add_nodes(n)
        # Source side is x = 0 (keep), sink side x = 1 (switch): s->i is cut when i switches, i->t when it keeps. Only
        # the difference matters, so the smaller of the two is shifted to zero and every capacity is non-negative.
        g.add_grid_tedges(ids, np.maximum(delta, 0.0), np.maximum(-delta, 0.0))
        keep = (cap > 0) | (rcap > 0)        # the arc a -> b is cut when a keeps and b switches, b -> a the other way
        if not keep.all():
            ga, gb, cap, rcap = ga[keep], gb[keep], cap[keep], rcap[keep]
        if len(cap):
            g.add_edges(ga, gb, cap, rcap)
        g.maxflow()
        changed = nodes[g.get_grid_segments(ids)]
        if not len(changed):
            return False
        return self._apply(alpha, changed)

    def _terms(self, alpha: int, e_both: np.ndarray, a_both: np.ndarray, b_both: np.ndarray, ga: np.ndarray,
               gb: np.ndarray, e_a: np.ndarray, e_b: np.ndarray) -> tuple[np.ndarray, ...]:
        """The move's pairwise terms. For edges inside the graph: the arcs' capacities a -> b and b -> a, and the x = 1
        costs they leave on their nodes (graph ids `on`, costs `gain`); for edges to a constant node: V(alpha, l_b) on
        e_a and V(l_a, alpha) on e_b."""
        lab, big_a = self.lab, self.cur_pair[e_both]            # A = V(l_a, l_b): the current cost
        if self.potts_w is not None:
            # Potts with w >= 0, both ends other than alpha: B = C = w, D = 0. Where the ends agree (A = 0) the term is
            # w [x_a != x_b], an arc of w each way; where they differ (A = w) it costs w unless both switch, an arc
            # a -> b of w and -w on b's switching. Only the differing edges, few in a smooth labelling, reach the nodes.
            w = self.potts_w
            wb = w[e_both]
            split = np.flatnonzero(big_a)
            return (wb, wb - big_a, gb[split], -big_a[split], w[e_a] * (lab[self.b[e_a]] != alpha),
                    w[e_b] * (lab[self.a[e_b]] != alpha))
        al = np.full(len(e_both), alpha, np.intp)
        big_b = _costs(self.pairwise, e_both, lab[a_both], al)   # B = V(l_a, alpha)
        big_c = _costs(self.pairwise, e_both, al, lab[b_both])   # C = V(alpha, l_b)
        big_d = _costs(self.pairwise, e_both, al, al)            # D = V(alpha, alpha)
        cap = big_b + big_c - big_a - big_d
        short = np.flatnonzero(cap < 0)
        if len(short):
            # Not submodular: raise B and C by half the deficit each (an upper bound of the move energy, tight at x = 0).
            scale = np.abs(big_a[short]) + np.abs(big_b[short]) + np.abs(big_c[short]) + np.abs(big_d[short])
            self.result.truncated += int(np.count_nonzero(-cap[short] > _SUBMODULAR_RTOL * scale))
            lift = -cap[short] / 2
            big_b[short] += lift
            big_c[short] += lift
            cap[short] = 0.0
        # Edges to a constant node: x = 0 keeps V(l_a, l_b), x = 1 pays V(alpha, l_b) (or V(l_a, alpha) from the b side).
        c_a = _costs(self.pairwise, e_a, np.full(len(e_a), alpha, np.intp), lab[self.b[e_a]])
        b_b = _costs(self.pairwise, e_b, lab[self.a[e_b]], np.full(len(e_b), alpha, np.intp))
        return (cap, np.zeros(len(cap)), np.concatenate([ga, gb]), np.concatenate([big_c - big_a, big_d - big_c]), c_a,
                b_b)

    def _apply(self, alpha: int, changed: np.ndarray) -> bool:
        """Take the move `changed` -> alpha if the true (untruncated) energy goes down; only their terms are evaluated."""
        lab, a, b = self.lab, self.a, self.b
        ptr, inc, is_a = self.incidence
        moved = np.zeros(len(lab), bool)
        moved[changed] = True
        # The incident edges of the moved nodes, each once: from its a end, or from its b end if a did not move.
        counts = ptr[changed + 1] - ptr[changed]
        slot = np.repeat(ptr[changed] - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))
        edge, from_a = inc[slot], is_a[slot]
        edge = edge[from_a | ~moved[a[edge]]]
        la, lb = lab[a[edge]], lab[b[edge]]
        la = np.where(moved[a[edge]], alpha, la)
        lb = np.where(moved[b[edge]], alpha, lb)
        new_pair = _costs(self.pairwise, edge, la, lb)
        new_unary = self.unary[changed, alpha]
        change = float((new_unary - self.cur_unary[changed]).sum() + (new_pair - self.cur_pair[edge]).sum())
        if not change < 0:
            return False
        lab[changed] = alpha
        self.cur_unary[changed] = new_unary
        self.cur_pair[edge] = new_pair
        self.result.moves += 1
        return True
