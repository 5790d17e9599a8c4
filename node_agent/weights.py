"""The four algorithms as pairs of weight matrices (WR on rewards, WV on values), docs/model.md section 5."""

from __future__ import annotations

import numpy as np

# Distributors from which F is summed over each node's neighbours only, in the engine and in a node
# (bench/scale.py): the same terms in the same ascending order, so the same sums (a zero may differ in sign).
SPARSE_WEIGHTS_MIN_DIST = 24


def average_row(i: int, live_neighbours, n_nodes: int, self_weight: float = -1.0) -> np.ndarray:
    """(N,) row i of F: 1 / (1 + deg_i) on i and its live distributor neighbours, else 0.

    ``self_weight`` in [0, 1] (learning.f_self_weight) puts that weight on i and shares the rest
    equally among the neighbours; -1 is the simple average. A node without neighbours weighs itself 1.
    """
    nb = sorted(set(int(j) for j in live_neighbours) - {i})
    row = np.zeros(n_nodes)
    if self_weight < 0 or not nb:
        row[[i, *nb]] = 1.0 / (1 + len(nb))
    else:
        row[nb] = (1.0 - self_weight) / len(nb)
        row[i] = self_weight
    return row


def weight_rows(algorithm: str, i: int, live_neighbours, n_nodes: int,
                self_weight: float = -1.0) -> tuple[np.ndarray, np.ndarray]:
    """Row i of (WR, WV) for an algorithm (F's self weight as in average_row); all a node needs of them."""
    eye = np.zeros(n_nodes)
    eye[i] = 1.0
    if algorithm == "global":
        return np.ones(n_nodes), eye
    if algorithm == "local":
        return eye, eye.copy()
    if algorithm == "dreward":
        return average_row(i, live_neighbours, n_nodes, self_weight), eye
    if algorithm == "dvf":
        return eye, average_row(i, live_neighbours, n_nodes, self_weight)
    raise ValueError(f"unknown algorithm {algorithm!r} (dvf.config.ALGORITHMS lists the four)")


def weight_matrices(algorithm: str, adjacency: np.ndarray, self_weight: float = -1.0) -> tuple[np.ndarray, np.ndarray]:
    """(WR, WV), each (N, N), for an algorithm on a distributor adjacency matrix (N, N) bool."""
    n = adjacency.shape[0]
    rows = [weight_rows(algorithm, i, np.flatnonzero(adjacency[i]), n, self_weight) for i in range(n)]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def needs_neighbours(algorithm: str) -> tuple[bool, bool]:
    """Whether a node must wait for its neighbours' rewards, and for their values, each tick."""
    return algorithm == "dreward", algorithm == "dvf"


Terms = tuple[tuple[int, ...], tuple[float, ...]]  # the columns a node sums over and their weights


def row_terms(algorithm: str, i: int, reported, n_nodes: int, self_weight: float = -1.0) -> tuple[Terms, Terms]:
    """Row i of WR and of WV over the neighbours that reported, each as (columns, weights) of Python numbers.

    The columns are all N as in the engine's dense sums, or from SPARSE_WEIGHTS_MIN_DIST distributors
    on, as there, the nonzero ones ascending: summed in this order they give the engine's bits.
    """
    pair = weight_rows(algorithm, i, reported, n_nodes, self_weight)
    return _columns(pair[0], i, n_nodes), _columns(pair[1], i, n_nodes)


def _columns(w: np.ndarray, i: int, n_nodes: int) -> Terms:
    cols = np.arange(n_nodes) if n_nodes < SPARSE_WEIGHTS_MIN_DIST else np.flatnonzero(w)
    if cols.size == 0:
        cols = np.array([i])
    return tuple(cols.tolist()), tuple(np.asarray(w[cols], dtype=np.float64).tolist())
