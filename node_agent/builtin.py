"""The four built-in rules through the agent protocol: one adapter over the tabular kernels (docs/agents.md).

A node of the four runs its own fast path (node_agent/service.py); this adapter is what runs them
beside a user's agents in process, and what shows that the protocol expresses them: its cost series
equals the engine's, bit for bit (tests/test_agents.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from node_agent import qlearning as ql
from node_agent.agent import OneTable, TabularAgents, scalar_face
from node_agent.protocol import Draws, Heard, NodeSpec, Observation
from node_agent.weights import Terms, needs_neighbours, row_terms

TABLE_PREFIX = "table/"  # state_dict keys of the table's arrays


class TableAgent:
    """Tabular Q-learning of one distributor with one of the four weightings (global, local, dreward, dvf)."""

    def __init__(self, spec: NodeSpec, algorithm: str) -> None:
        self.spec, self.algorithm = spec, algorithm
        need_r, need_v = needs_neighbours(algorithm)
        self.needs_neighbours = need_r or need_v
        self.needs_global_reward = algorithm == "global"
        lr = spec.timeline.learning
        self.agents = TabularAgents([spec.n_states], [spec.n_actions], [spec.index], [spec.trial], spec.timeline,
                                    False, budget_mib=lr.node_table_budget_mib)
        self.table = scalar_face(self.agents)
        self.acted: dict[int, tuple[int, int]] = {}  # tick -> (state, action) of the last two acts
        self._rows: dict[tuple[int, ...], tuple[Terms, Terms]] = {}
        self._name_of = {k: j for j, k in spec.neighbour_index.items()}

    def value(self, obs: Observation) -> float:
        """V(x') = max_a Q[x', a] from the not yet updated table."""
        return self.table.values(obs.state)

    def act(self, obs: Observation, draws: Draws) -> int:
        """Epsilon-greedy from the act state, with the tick's handed draws (a sparse table takes the same itself)."""
        s = obs.act_state
        if isinstance(self.table, OneTable):
            a, _ = self.table.act_drawn(obs.tick, s, draws.explore, draws.action, draws.tie)
        else:
            a, _ = self.table.act(obs.tick, s)
        self.acted = {t: sa for t, sa in self.acted.items() if t >= obs.tick - 1}
        self.acted[obs.tick] = (s, a)
        return a

    def learn(self, obs: Observation, heard: Heard) -> None:
        """Q[x, a] of the tick before toward sum_j WR_ij R_j + gamma sum_j WV_ij V_j, F over those heard."""
        spec, t = self.spec, obs.tick
        s, a = self.acted[t - 1]
        reported = tuple(sorted(spec.neighbour_index[j] for j in heard.values))
        terms = self._rows.get(reported)
        if terms is None:
            terms = self._rows[reported] = row_terms(self.algorithm, spec.index, reported, spec.n_distributors,
                                                     spec.timeline.learning.f_self_weight)
        (r_cols, wr), (v_cols, wv) = terms
        i, name = spec.index, self._name_of
        if self.algorithm == "global":
            reward_term = heard.global_reward
        else:
            reward_term = ql.weighted_sum_one(wr, [heard.own_reward if k == i else heard.rewards.get(name.get(k), 0.0)
                                                   for k in r_cols])
        value_term = ql.weighted_sum_one(wv, [heard.own_value if k == i else heard.values.get(name.get(k), 0.0)
                                              for k in v_cols])
        self.table.learn(t - 1, s, a, reward_term, value_term)

    def state_dict(self) -> dict[str, Any]:
        """The table's arrays and the last two acts."""
        return {**{TABLE_PREFIX + k: v for k, v in self.agents.table_arrays().items()},
                "acted": [[t, s, a] for t, (s, a) in sorted(self.acted.items())]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Back to a state_dict()."""
        self.agents.load_tables({k[len(TABLE_PREFIX):]: np.asarray(v) for k, v in state.items()
                                 if k.startswith(TABLE_PREFIX)})
        self.acted = {int(t): (int(s), int(a)) for t, s, a in state["acted"]}


class Global(TableAgent):
    """The global-reward rule as a user's agent would be named: node_agent.builtin:Global."""

    def __init__(self, spec: NodeSpec) -> None:
        super().__init__(spec, "global")


class Local(TableAgent):
    """The local rule as a user's agent would be named: node_agent.builtin:Local."""

    def __init__(self, spec: NodeSpec) -> None:
        super().__init__(spec, "local")


class DReward(TableAgent):
    """The distributed-reward rule as a user's agent would be named: node_agent.builtin:DReward."""

    def __init__(self, spec: NodeSpec) -> None:
        super().__init__(spec, "dreward")


class Dvf(TableAgent):
    """The distributed-value-function rule as a user's agent would be named: node_agent.builtin:Dvf.

    `dvf up --agent node_agent.builtin:Dvf` runs the rule through the protocol in node processes (a
    UserNode), which must give what the built-in's fast path gives (tests/test_agents.py).
    """

    def __init__(self, spec: NodeSpec) -> None:
        super().__init__(spec, "dvf")
