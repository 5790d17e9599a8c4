"""Tabular learners of a batch of (run, node) pairs: Q tables plus counter-based draws, no I/O."""

from __future__ import annotations

import os

import numpy as np

from dvf import rng
from dvf.errors import DvfError
from dvf.ticks import Timeline
from node_agent import qlearning as ql

DRAW_BLOCK = 256  # ticks of random draws computed at once


class TableMemoryError(DvfError, MemoryError):
    """Q tables that do not fit in this machine's memory; the message says how big and what to change."""


def check_table_memory(entries: int, n_runs: int) -> None:
    """TableMemoryError if n_runs tables of `entries` float32 each need more than this machine's memory."""
    need = entries * n_runs * 4
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > have:
        raise TableMemoryError(f"the Q tables of {n_runs} run(s) need {need / 2**30:,.1f} GiB ({entries:,} entries "
                               f"each), more than this machine's {have / 2**30:,.1f} GiB; run fewer trials at once "
                               f"or use a grid with fewer lines per distributor (see `dvf grid`)")


class TabularAgents:
    """Q tables of B runs x N nodes; the engine holds all nodes, a node process holds itself (1 x 1)."""

    def __init__(self, n_states, n_actions, node_ids, trials, timeline: Timeline) -> None:
        check_table_memory(sum(int(s) * int(a) for s, a in zip(n_states, n_actions, strict=True)), len(trials))
        self.layout = ql.table_layout(n_states, n_actions)
        self.trials = np.asarray(trials, dtype=np.int64)
        self.node_ids = np.asarray(node_ids, dtype=np.int64)
        self.q = ql.new_tables(self.layout, self.trials.size)
        self.timeline = timeline
        streams = np.array([rng.Stream.EXPLORE, rng.Stream.ACTION, rng.Stream.TIE])
        # (3, B, N) keys of the three acting streams.
        self._keys = rng.key(timeline.protocol.seed, self.trials[None, :, None], streams[:, None, None],
                             self.node_ids[None, None, :])
        self._u_t0, self._u = -1, np.empty((0,))

    def _draws(self, tick: int) -> np.ndarray:
        """(3, B, N) uniforms of tick; drawn for a block of ticks at once since they are pure."""
        k = tick - self._u_t0
        if self._u_t0 < 0 or not 0 <= k < len(self._u):
            self._u_t0, k = tick, 0
            ticks = np.arange(tick, tick + DRAW_BLOCK)[:, None, None, None]
            self._u = rng.uniform_from_key(self._keys[None], ticks)
        return self._u[k]

    def act(self, tick: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B, N) chosen at `tick` in states s (B, N), and V(s) from the same table."""
        u = self._draws(tick)
        eps = self.timeline.epsilon(tick)
        return ql.act(self.q, self.layout, s, eps, u[0], u[1], u[2])

    def values(self, s: np.ndarray) -> np.ndarray:
        """(B, N) V(s) = max_a Q[s, a]."""
        return ql.state_values(self.q, self.layout, s)

    def learn(self, tick: int, s: np.ndarray, a: np.ndarray, reward_term: np.ndarray,
              value_term: np.ndarray) -> None:
        """Update Q[s, a] of the transition of `tick` (a no-op in the evaluation phase)."""
        if not self.timeline.learns(tick):
            return
        target = ql.td_target(reward_term, value_term, self.timeline.learning.gamma)
        ql.update(self.q, self.layout, s, a, target, self.timeline.alpha(tick))
