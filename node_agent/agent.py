"""Tabular learners of a batch of (run, node) pairs: Q tables plus counter-based draws, no I/O."""

from __future__ import annotations

import hashlib
import os

import numpy as np

from dvf import pages, rng
from dvf.errors import DvfError
from dvf.kernel import compiled_for
from dvf.ticks import Timeline
from node_agent import qlearning as ql

DRAW_BLOCK = 256  # ticks of random draws computed at once


class TableMemoryError(DvfError, MemoryError):
    """Q tables that do not fit in this machine's memory; the message says how big and what to change."""


def check_table_memory(entries: int, n_runs: int) -> None:
    """TableMemoryError if n_runs tables of `entries` float32 each need more than this machine's memory."""
    need = entries * n_runs * 4
    have = physical_memory_bytes()
    if need > have:
        raise TableMemoryError(f"the Q tables of {n_runs} run(s) need {need / 2**30:,.1f} GiB ({entries:,} entries "
                               f"each), more than this machine's {have / 2**30:,.1f} GiB; run fewer trials at once "
                               f"or use a grid with fewer lines per distributor (see `dvf grid`)")


def physical_memory_bytes() -> int:
    """This machine's memory."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def wants_sparse(entries_per_node: list[int], n_runs: int, budget_mib: float) -> bool:
    """Whether tables go sparse: a node's dense table over the budget, or the batch's over half the memory."""
    return (max(entries_per_node) * 4 > budget_mib * 2**20
            or sum(entries_per_node) * n_runs * 4 > physical_memory_bytes() // 2)


def tables_sha256(arrays: dict[str, np.ndarray]) -> str:
    """TabularAgents.table_sha256 of the arrays its table_arrays() gave (a checkpoint's copy, say)."""
    if "keys" not in arrays:
        h = hashlib.sha256()
        for x in arrays.values():
            h.update(np.ascontiguousarray(x))  # the C-order bytes, without a copy of a big table
        return h.hexdigest()
    return hashlib.sha256(arrays["keys"].tobytes() + arrays["rows"][arrays["ids"]].tobytes()).hexdigest()


class TabularAgents:
    """Q tables of B runs x N nodes; the engine holds all nodes, a node process holds itself (1 x 1).

    Dense (`q`, B x entries) unless the tables are too big (wants_sparse): then `sparse` holds only the
    rows written so far. Both give the same actions, values and updates, bit for bit.
    """

    def __init__(self, n_states, n_actions, node_ids, trials, timeline: Timeline, compiled: bool | None = None,
                 budget_mib: float | None = None) -> None:
        """`budget_mib`: a distributor's dense table beyond it goes sparse (default learning.table_budget_mib)."""
        entries = [int(s) * int(a) for s, a in zip(n_states, n_actions, strict=True)]
        self.layout = ql.table_layout(n_states, n_actions)
        self.trials = np.asarray(trials, dtype=np.int64)
        self.compiled = compiled_for(self.trials.size, compiled)  # the kernels' form (same bits either way)
        self._force = compiled  # the sparse store's probes go by their own batch unless forced
        self.node_ids = np.asarray(node_ids, dtype=np.int64)
        self.sparse: ql.SparseRows | None = None
        self.q: np.ndarray | None = None
        self.updated: np.ndarray | None = None  # (B, entries) bool, only for learning.q_first_update = "replace"
        lr = timeline.learning
        if wants_sparse(entries, self.trials.size, lr.table_budget_mib if budget_mib is None else budget_mib):
            if lr.q_first_update != "average":
                raise DvfError(f"learning.q_first_update = {lr.q_first_update!r} needs dense tables, and these "
                               f"({max(entries):,} entries per node) are sparse; use it on smaller grids")
            self.sparse = ql.SparseRows(self.layout.a_max, fill=lr.q_init, compiled=self._force)
        else:
            check_table_memory(sum(entries), self.trials.size)
            self.q = ql.new_tables(self.layout, self.trials.size, lr.q_init)
            if lr.q_first_update == "replace":
                self.updated = np.zeros(self.q.shape, dtype=bool)
        self.timeline = timeline
        streams = np.array([rng.Stream.EXPLORE, rng.Stream.ACTION, rng.Stream.TIE])
        # (3, B, N) keys of the three acting streams.
        self._keys = rng.key(timeline.protocol.seed, self.trials[None, :, None], streams[:, None, None],
                             self.node_ids[None, None, :])
        self._u_t0, self._u = -1, np.empty((0,))
        # Sparse: the states of the last two acts and their rows (an act comes before the update of the one before).
        # With the rows the store held then: if it holds no more, a state absent then is absent still.
        self._acted: list[tuple[np.ndarray, np.ndarray, int]] = []

    def _draws(self, tick: int) -> np.ndarray:
        """(3, B, N) uniforms of tick; drawn for a block of ticks at once since they are pure."""
        k = tick - self._u_t0
        if self._u_t0 < 0 or not 0 <= k < len(self._u):
            self._u_t0, k = tick, 0
            self._u = rng.uniform_ticks(self._keys, tick, DRAW_BLOCK, self.compiled)
        return self._u[k]

    def act(self, tick: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B, N) chosen at `tick` in states s (B, N), and V(s) from the same table."""
        u = self._draws(tick)
        eps = self.timeline.epsilon(tick)
        if self.timeline.learning.tie_break == "first":
            u = (u[0], u[1], np.zeros_like(u[2]))  # always the first tied action
        if self.sparse is not None:
            # The rows of s are kept for the update of the transition from s (learn), which comes next.
            ids = self.sparse.find(ql.row_keys(self.layout, np.ascontiguousarray(s, dtype=np.int64)))
            self._acted = [*self._acted[-1:], (s, ids, self.sparse.n)]
            return ql.sparse_act(self.sparse, self.layout, s, eps, u[0], u[1], u[2], self.compiled, ids)
        return ql.act(self.q, self.layout, s, eps, u[0], u[1], u[2], self.compiled)

    def explores(self, tick: int) -> np.ndarray:
        """(B, N) whether each node's action at `tick` is a random one (epsilon-greedy's draw), not greedy."""
        return self._draws(tick)[0] < self.timeline.epsilon(tick)

    def values(self, s: np.ndarray) -> np.ndarray:
        """(B, N) V(s) = max_a Q[s, a]."""
        if self.sparse is not None:
            return ql.sparse_state_values(self.sparse, self.layout, s, self.compiled)
        return ql.state_values(self.q, self.layout, s, self.compiled)

    # ---- the tables as a whole (checkpoints, digests) ----------------------------------------------------------
    def table_arrays(self) -> dict[str, np.ndarray]:
        """The tables as named arrays: `q` (and `updated`) if dense, or `keys`, `ids`, `rows` (sparse)."""
        if self.sparse is not None:
            return self.sparse.arrays()
        return {"q": self.q} if self.updated is None else {"q": self.q, "updated": self.updated}

    def load_tables(self, arrays: dict[str, np.ndarray]) -> None:
        """Back to tables saved by table_arrays (CheckpointError-free: the caller checked the names).

        Sparse tables also take dense ones (`q` of the right shape: a run saved with a bigger budget).
        """
        if self.sparse is None:
            pages.assign(self.q, arrays["q"])
            if self.updated is not None:
                pages.assign(self.updated, arrays["updated"])
        else:
            self.sparse.load(arrays if "keys" in arrays else ql.rows_of_dense(self.layout, arrays["q"],
                                                                            self.sparse.fill))
            self._acted = []

    def accepts(self, arrays: dict[str, np.ndarray]) -> bool:
        """Whether load_tables can take these arrays (a checkpoint's): its own storage, or dense ones of its shape.

        Dense tables take what table_shapes() names, which the checkpoint's load has checked already.
        """
        if self.sparse is None:
            return True
        if "keys" in arrays:
            return all(k in arrays for k in ("ids", "rows"))
        return "q" in arrays and arrays["q"].shape == (self.trials.size, self.layout.total)

    def reset_tables(self) -> None:
        """All entries back to their initial value (learning.q_init)."""
        if self.sparse is None:
            self.q = ql.new_tables(self.layout, self.trials.size, self.timeline.learning.q_init)  # unmapped again
            if self.updated is not None:
                self.updated = np.zeros(self.q.shape, dtype=bool)
        else:
            self.sparse = ql.SparseRows(self.layout.a_max, fill=self.timeline.learning.q_init, compiled=self._force)
            self._acted = []

    def table_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shapes a saved dense table must have (a sparse one has no fixed shape)."""
        return {k: v.shape for k, v in self.table_arrays().items()} if self.sparse is None else {}

    def table_sha256(self) -> str:
        """Digest of the tables: of the dense bytes, or of the written rows in key order (sparse)."""
        return tables_sha256(self.table_arrays())

    def dense_tables(self) -> np.ndarray:
        """(B, entries) float32 tables, sparse ones expanded (for digests and tests of small grids)."""
        if self.sparse is None:
            return self.q
        q = ql.new_tables(self.layout, self.trials.size, self.timeline.learning.q_init)
        a = self.sparse.arrays()
        run, state = np.divmod(a["keys"], self.layout.states_total)
        node = np.searchsorted(self.layout.state_offset, state, side="right") - 1
        s_local = state - self.layout.state_offset[node]
        for k in range(a["keys"].size):  # fine for the tables a test expands
            i = node[k]
            lo = self.layout.offset[i] + s_local[k] * self.layout.n_actions[i]
            q[run[k], lo : lo + self.layout.n_actions[i]] = a["rows"][a["ids"][k], : self.layout.n_actions[i]]
        return q

    def learn_weighted(self, tick: int, s: np.ndarray, a: np.ndarray, w_r: tuple[np.ndarray, np.ndarray],
                       r: np.ndarray, w_v: tuple[np.ndarray, np.ndarray], v: np.ndarray) -> None:
        """learn() with the terms summed here: weights (ql.DENSE, (B, N, N)) or ql.sparse_weights, rewards, V(x')."""
        if not self.timeline.learns(tick):
            return
        if self.sparse is not None:
            self.learn(tick, s, a, ql.weighted_sum_sparse(*w_r, r, self.compiled),
                       ql.weighted_sum_sparse(*w_v, v, self.compiled))
            return
        ql.learn(self.q, self.layout, s, a, w_r, r, w_v, v, self.timeline.learning.gamma, self.timeline.alpha(tick),
                 self.timeline.bootstraps(tick), self.updated, self.compiled)

    def learn(self, tick: int, s: np.ndarray, a: np.ndarray, reward_term: np.ndarray,
              value_term: np.ndarray) -> None:
        """Update Q[s, a] of the transition of `tick` (a no-op in the evaluation phase)."""
        if not self.timeline.learns(tick):
            return
        if not self.timeline.bootstraps(tick):
            value_term = np.zeros_like(value_term)  # learning.episode_end = "terminal"
        target = ql.td_target(reward_term, value_term, self.timeline.learning.gamma)
        if self.sparse is not None:
            ids, n_then = next(((ids, n) for s_acted, ids, n in self._acted if s_acted is s), (None, 0))
            ql.sparse_update(self.sparse, self.layout, s, a, target, self.timeline.alpha(tick), self.compiled, ids,
                             n_then)
        else:
            ql.update(self.q, self.layout, s, a, target, self.timeline.alpha(tick), self.updated, self.compiled)


class OneTable:
    """The scalar face of a dense 1 x 1 TabularAgents (a node process): ints and floats in and out, no arrays.

    Interpreted numpy costs a microsecond or more per call and per element; a node's tick makes dozens
    of them. This reads the same table (a float32 memoryview: a store rounds as np.float32 does), takes
    the same draws and does the same double operations in the same order as the kernels, so the picks,
    values and updates are the same bits (tests/test_kernels.py checks it against them).
    """

    def __init__(self, agents: TabularAgents) -> None:
        if agents.sparse is not None or agents.q is None or agents.q.shape[0] != 1 or agents.layout.n_states.size != 1:
            raise ValueError("OneTable needs the dense table of one run and one node")
        self.agents, self.timeline = agents, agents.timeline
        self.n_a = int(agents.layout.n_actions[0])
        self.gamma = float(agents.timeline.learning.gamma)
        self.first = agents.timeline.learning.tie_break == "first"
        self._q: np.ndarray | None = None
        self._u_t0, self._u = -1, []

    def _table(self) -> tuple[memoryview, memoryview | None]:
        """Flat views of the table and its `updated` marks (rebuilt when the agents get new arrays)."""
        a = self.agents
        if self._q is not a.q:
            self._q = a.q
            self._views = memoryview(a.q.reshape(-1)), None if a.updated is None else memoryview(a.updated.reshape(-1))
        return self._views

    def _draws(self, tick: int) -> list[float]:
        """[explore, action, tie] uniforms of tick, the agents' own numbers, a block at a time."""
        k = tick - self._u_t0
        if self._u_t0 < 0 or not 0 <= k < len(self._u):
            self._u_t0, k = tick, 0
            self._u = rng.uniform_ticks(self.agents._keys, tick, DRAW_BLOCK, False).reshape(DRAW_BLOCK, 3).tolist()
        return self._u[k]

    def act(self, tick: int, s: int) -> tuple[int, float]:
        """ql.act for one state: (epsilon-greedy action, V(s))."""
        return self.act_drawn(tick, s, *self._draws(tick))

    def act_drawn(self, tick: int, s: int, u_explore: float, u_action: float, u_tie: float) -> tuple[int, float]:
        """act() with the tick's three uniforms given (an agent is handed them: node_agent.protocol.Draws)."""
        return ql.act_one(self._table()[0], s * self.n_a, self.n_a, u_explore < self.timeline.epsilon(tick),
                          u_action, 0.0 if self.first else u_tie)

    def values(self, s: int) -> float:
        """V(s) = max_a Q[s, a]."""
        lo = s * self.n_a
        return max(self._table()[0][lo : lo + self.n_a].tolist())

    def learn(self, tick: int, s: int, a: int, reward_term: float, value_term: float) -> None:
        """TabularAgents.learn of one transition (a no-op in the evaluation phase)."""
        tl = self.timeline
        if not tl.learns(tick):
            return
        if not tl.bootstraps(tick):
            value_term = 0.0
        q, updated = self._table()
        ql.update_one(q, s * self.n_a + a, reward_term + self.gamma * value_term, tl.alpha(tick), updated)


class KernelTable:
    """OneTable's face on a sparse 1 x 1 TabularAgents (a distributor with many lines): through its kernels.

    The sparse update reuses the rows its act found when given the very state array acted on, so the
    arrays of the last two acts are kept with their states.
    """

    def __init__(self, agents: TabularAgents) -> None:
        self.agents = agents
        self._acted: list[tuple[int, np.ndarray]] = []  # (state, the array acted on) of the last two acts

    def act(self, tick: int, s: int) -> tuple[int, float]:
        """TabularAgents.act for one state: (epsilon-greedy action, V(s))."""
        s_arr = np.array([[s]])
        self._acted = [*self._acted[-1:], (s, s_arr)]
        a, v = self.agents.act(tick, s_arr)
        return int(a[0, 0]), float(v[0, 0])

    def values(self, s: int) -> float:
        """V(s) = max_a Q[s, a]."""
        return float(self.agents.values(np.array([[s]]))[0, 0])

    def learn(self, tick: int, s: int, a: int, reward_term: float, value_term: float) -> None:
        """TabularAgents.learn of one transition (a no-op in the evaluation phase)."""
        s_arr = next((arr for st, arr in reversed(self._acted) if st == s), None)
        self.agents.learn(tick, np.array([[s]]) if s_arr is None else s_arr, np.array([[a]]), np.array([[reward_term]]),
                          np.array([[value_term]]))


def scalar_face(agents: TabularAgents) -> OneTable | KernelTable:
    """A 1 x 1 table's ints-and-floats face: OneTable for a dense one, KernelTable for a sparse one."""
    return OneTable(agents) if agents.sparse is None else KernelTable(agents)
