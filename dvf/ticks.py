"""The tick protocol, written once: episodes, phases, schedules and what a node does at a tick.

docs/model.md sections 6-7. Tick t: every node holds x_t and a_t; the plant applies a_t, solves and
gives each node R_i and x_{t+1}; when an episode ends there, the plant resets the resistors and the
node acts from the reset state instead. The node takes V(x_{t+1}) (before any reset) and its next
action from its not yet updated table, publishes both, then updates Q[x_t, a_t] if tick t learns.
The engine, the plant and node processes, the PettingZoo env's tests and the benches call this.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from dvf.config import LearningConfig, ProtocolConfig


class Actor(Protocol):
    """Tables that act and value states: (B, N) arrays, or one state's ints and floats.

    node_agent.agent.TabularAgents takes and gives batches; its scalar faces (node_agent.agent.scalar_face)
    take an int state and give an int action and a float value.
    """

    def act(self, tick: int, s: Any) -> tuple[Any, Any]:
        """Actions chosen at `tick` in states s, and V(s) from the same rows."""
        ...

    def values(self, s: Any) -> Any:
        """V(s) = max_a Q[s, a]."""
        ...


@dataclass(frozen=True)
class Timeline:
    """The ticks of one run: when episodes start, which ticks learn, and the alpha and epsilon schedules."""

    protocol: ProtocolConfig
    learning: LearningConfig

    @property
    def total(self) -> int:
        """Ticks of the whole run."""
        return self.protocol.total_steps

    def resets_after(self, t: int) -> bool:
        """Whether a new episode starts at tick t + 1, after the plant has applied tick t's actions."""
        return (t + 1) % self.protocol.episode_steps == 0 and t + 1 < self.total

    def is_final(self, t: int) -> bool:
        """Whether the observation of tick t is the run's last: publish and learn (if tick t - 1 learns), never act."""
        return t >= self.total

    def learns(self, t: int) -> bool:
        """Whether the transition of tick t (x_t, a_t -> x_{t+1}) updates the tables."""
        return t < self.protocol.learn_steps

    def phase(self, t: int) -> str:
        """The phase tick t belongs to: "learn" or "eval"."""
        return "learn" if self.learns(t) else "eval"

    def alpha(self, t: int) -> float:
        """Learning rate of the transition of tick t: alpha0 * alpha_decay ** (t / learn_steps) (alpha_shape)."""
        lr = self.learning
        if lr.alpha_shape == "constant":
            return lr.alpha0
        if lr.alpha_shape == "linear":
            return lr.alpha0 * (1.0 - (1.0 - lr.alpha_decay) * t / self.protocol.learn_steps)
        return lr.alpha0 * lr.alpha_decay ** (t / self.protocol.learn_steps)

    def bootstraps(self, t: int) -> bool:
        """Whether the target of tick t's transition includes gamma * V(x'): not at an episode's end if terminal."""
        return self.learning.episode_end == "bootstrap" or (t + 1) % self.protocol.episode_steps != 0

    def epsilon(self, t: int) -> float:
        """Exploration rate when acting at tick t: 1, then a geometric decay to eps_final, then eval_epsilon."""
        lr, n = self.learning, self.protocol.learn_steps
        if t >= n:
            return lr.eval_epsilon
        hold = int(round(lr.eps_hold_frac * n))
        if t < hold:
            return 1.0
        if lr.eps_shape == "linear":
            return 1.0 - (1.0 - lr.eps_final) * (t - hold) / max(1, n - hold)
        return lr.eps_final ** ((t - hold) / max(1, n - hold))


def act_and_value(actor: Actor, tick: int, s_next: Any, s_reset: Any | None, final: bool) -> tuple[Any | None, Any]:
    """A node's step at the observation of `tick`: its next action (None when final) and V(x') to publish.

    ``s_next`` is x', the state the transition ended in; ``s_reset`` the state of a new episode
    that started at `tick` (None if none). V is always of x' (the last transition of an episode
    bootstraps from it: a time limit, not a terminal state); the action is from the reset state.
    """
    if final:
        return None, actor.values(s_next)
    if s_reset is None:
        return actor.act(tick, s_next)
    v_next = actor.values(s_next)
    a_next, _ = actor.act(tick, s_reset)
    return a_next, v_next
