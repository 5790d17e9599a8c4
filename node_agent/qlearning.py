"""Pure tabular Q-learning kernels over a batch of runs and nodes (docs/model.md section 5).

All nodes' tables of one run live in one flat float32 row; node i owns the slice
``offset[i] : offset[i] + n_states[i] * n_actions[i]`` laid out state-major.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class TableLayout:
    """Where each node's table lives inside a run's flat Q row."""

    n_states: np.ndarray  # (N,)
    n_actions: np.ndarray  # (N,)
    offset: np.ndarray  # (N,)
    total: int  # entries per run
    a_max: int
    valid: np.ndarray  # (N, a_max) bool: the actions each node has
    action_offset: np.ndarray  # (N, a_max) column of each action, 0 where the node lacks it


def table_layout(n_states: np.ndarray, n_actions: np.ndarray) -> TableLayout:
    """Flat layout of the tables of nodes with these state and action counts."""
    n_states = np.asarray(n_states, dtype=np.int64)
    n_actions = np.asarray(n_actions, dtype=np.int64)
    sizes = n_states * n_actions
    offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    a_max = int(n_actions.max())
    a = np.arange(a_max)
    valid = a < n_actions[:, None]
    return TableLayout(n_states, n_actions, offset, int(sizes.sum()), a_max, valid, np.where(valid, a, 0))


def new_tables(layout: TableLayout, n_runs: int) -> np.ndarray:
    """(B, total) zero-initialised Q tables."""
    return np.zeros((n_runs, layout.total), dtype=np.float32)


def _row_index(layout: TableLayout, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices (B, N, A_max) of the Q rows of states s (B, N), and the valid-action mask."""
    base = layout.offset + s * layout.n_actions  # (B, N)
    return base[..., None] + layout.action_offset, layout.valid


def q_rows(q: np.ndarray, layout: TableLayout, s: np.ndarray) -> np.ndarray:
    """(B, N, A_max) Q values of states s (B, N); actions a node does not have are -inf."""
    idx, valid = _row_index(layout, s)
    run_base = (np.arange(q.shape[0]) * q.shape[1])[:, None, None]
    rows = np.take(q, run_base + idx)
    return np.where(valid, rows, -np.inf)


def state_values(q: np.ndarray, layout: TableLayout, s: np.ndarray) -> np.ndarray:
    """(B, N) V_i(s_i) = max_a Q_i[s_i, a] (float32)."""
    return q_rows(q, layout, s).max(axis=-1).astype(np.float32)


def greedy(rows: np.ndarray, u_tie: np.ndarray) -> np.ndarray:
    """(B, N) argmax of rows (B, N, A) with ties broken by u_tie: the floor(u * n)-th tied action."""
    best = rows.max(axis=-1, keepdims=True)
    tied = rows == best
    n_tied = tied.sum(axis=-1)
    pick = np.minimum((u_tie * n_tied).astype(np.int64), n_tied - 1)
    rank = np.cumsum(tied, axis=-1) - 1  # rank of each tied action among the tied
    return np.argmax(tied & (rank == pick[..., None]), axis=-1)


def act(q: np.ndarray, layout: TableLayout, s: np.ndarray, epsilon: float, u_explore: np.ndarray,
        u_action: np.ndarray, u_tie: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Epsilon-greedy joint actions (B, N) for states s (B, N), and V(s) (B, N) from the same rows.

    A node explores when ``u_explore < epsilon`` and then takes action ``floor(u_action * A_i)``.
    """
    rows = q_rows(q, layout, s)
    a_greedy = greedy(rows, u_tie)
    a_random = np.minimum((u_action * layout.n_actions).astype(np.int64), layout.n_actions - 1)
    return np.where(u_explore < epsilon, a_random, a_greedy), rows.max(axis=-1).astype(np.float32)


def weighted_sum(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(B, N) sum_j w[b, i, j] * x[b, j] in float64, accumulated strictly in ascending j.

    ``cumsum`` is sequential, so a node that sums only its own row (zeros elsewhere) is
    bit-identical to the batched engine.
    """
    prod = w * np.asarray(x, dtype=np.float64)[:, None, :]
    return np.cumsum(prod, axis=-1)[..., -1]


def td_target(reward_term: np.ndarray, value_term: np.ndarray, gamma: float) -> np.ndarray:
    """target_i = sum_j WR_ij R_j + gamma * sum_j WV_ij V_j(x'_j), from the two weighted sums."""
    return reward_term + gamma * value_term


def update(q: np.ndarray, layout: TableLayout, s: np.ndarray, a: np.ndarray, target: np.ndarray,
           alpha: float) -> None:
    """In place: Q[s, a] <- (1 - alpha) Q[s, a] + alpha * target, for every run and node."""
    flat = (np.arange(q.shape[0]) * q.shape[1])[:, None] + layout.offset + s * layout.n_actions + a
    q_flat = q.reshape(-1)  # a view: q is C-contiguous
    q_sa = q_flat[flat].astype(np.float64)
    q_flat[flat] = ((1.0 - alpha) * q_sa + alpha * target).astype(np.float32)
