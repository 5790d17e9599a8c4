"""Expected SARSA(0) on the distributed value function's target: a learning rule the paper does not have.

Each distributor keeps a float64 table Q[x, a] and, after the transition x, a -> x' with its reward R_i,
moves Q[x, a] toward

    R_i + gamma * (F_ii * V_i(x') + sum over the neighbours heard of F_ij * V_j(x'_j))

where F is the paper's average over the distributor and its neighbours heard at this tick (or
learning.f_self_weight on itself), and V(x') is the expected value of x' under the epsilon-greedy
policy of the tick, sum_a pi(a | x') Q[x', a], not the max of Q-learning. The schedules (alpha,
epsilon, when to bootstrap) are the run's (spec.timeline); the draws are the run's explore, action and
tie streams, so the same seed gives the same run. From the checkout's root:

    dvf check-agent examples/agents/sarsa.py:Sarsa --grid B
    dvf experiment --grid B --agent examples/agents/sarsa.py:Sarsa --trials 10
    dvf up --grid B --agent examples/agents/sarsa.py:Sarsa --out runs/sarsa
    dvf up --grid B --agent dvf --agent D1=examples/agents/sarsa.py:Sarsa --out runs/sarsa-d1
"""

from __future__ import annotations

from typing import Any

import numpy as np

from node_agent.protocol import Draws, Heard, NodeSpec, Observation

NONE = -1  # no act remembered yet (state_dict keeps plain ints)


class Sarsa:
    """Expected SARSA(0), epsilon-greedy, on its reward plus the F-weighted expected values of itself and neighbours."""

    needs_neighbours = True  # learn() takes the neighbours' V_j(x') of the tick

    def __init__(self, spec: NodeSpec) -> None:
        self.spec, self.tl = spec, spec.timeline
        lr = self.tl.learning
        self.gamma, self.f_self, self.first_tie = lr.gamma, lr.f_self_weight, lr.tie_break == "first"
        self.q = np.zeros((spec.n_states, spec.n_actions))
        # The last two acts as (tick, state, action): learn() at tick t updates the act of t - 1, and by then
        # the act of t has been taken (act before learn), except at the final observation.
        self.acts = [(NONE, NONE, NONE), (NONE, NONE, NONE)]

    def value(self, obs: Observation) -> float:
        """V(x') = (1 - eps) max_a Q[x', a] + eps mean_a Q[x', a]: the policy's expectation at eps of this tick.

        The action at x' is not chosen yet when value() is asked (and after a reset it is chosen from
        another state), so the expectation stands for SARSA's Q[x', a']; ties do not change it.
        """
        row = self.q[obs.state]
        eps = self.tl.epsilon(obs.tick)
        return float((1.0 - eps) * row.max() + eps * row.mean())

    def act(self, obs: Observation, draws: Draws) -> int:
        """Epsilon-greedy from obs.act_state with the run's draws: explore below eps, else a uniform tie pick."""
        s, n_a = obs.act_state, self.spec.n_actions
        if draws.explore < self.tl.epsilon(obs.tick):
            a = min(int(draws.action * n_a), n_a - 1)
        else:
            row = self.q[s]
            tied = np.flatnonzero(row == row.max())
            a = int(tied[0 if self.first_tie else min(int(draws.tie * tied.size), tied.size - 1)])
        self.acts = [self.acts[1], (obs.tick, s, a)]
        return a

    def learn(self, obs: Observation, heard: Heard) -> None:
        """Q[x, a] of tick obs.tick - 1 toward R_i + gamma * F-weighted V(x'), at the run's alpha of that tick."""
        t = obs.tick - 1
        _, s, a = next(act for act in self.acts if act[0] == t)
        target = heard.own_reward
        if self.tl.bootstraps(t):
            target += self.gamma * self._value_term(heard)
        alpha = self.tl.alpha(t)
        self.q[s, a] = (1.0 - alpha) * self.q[s, a] + alpha * target

    def _value_term(self, heard: Heard) -> float:
        """F_ii V_i + sum_j F_ij V_j over the neighbours heard, in the spec's neighbour order."""
        heard_nb = [j for j in self.spec.neighbours if j in heard.values]
        if not heard_nb:
            return heard.own_value
        if self.f_self < 0:  # the paper's F: the simple average over itself and those heard
            w_self = w_nb = 1.0 / (1 + len(heard_nb))
        else:
            w_self, w_nb = self.f_self, (1.0 - self.f_self) / len(heard_nb)
        return w_self * heard.own_value + sum(w_nb * heard.values[j] for j in heard_nb)

    def state_dict(self) -> dict[str, Any]:
        """The table (float64) and the last two acts as plain ints."""
        return {"q": self.q, "acts": [list(act) for act in self.acts]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Back to a state_dict()."""
        self.q = np.array(state["q"], dtype=np.float64)  # a copy: the saved array stays as it was
        self.acts = [tuple(int(x) for x in act) for act in state["acts"]]
