"""The agent protocol: what a distributor's learning rule is given and must answer, tick by tick (docs/agents.md).

A run constructs one agent object per distributor, `Agent(spec)`, and calls it in the node's tick
order (dvf/ticks.py): at the observation of tick t, first ``value`` (V_i(x') goes to the neighbours),
then ``act`` (the request of tick t; not at the run's final observation), then, once the neighbours'
messages of tick t are in, ``learn`` (the transition of tick t - 1 into this observation). The same
calls in the same order in process (`dvf experiment --agent`) and in a node process (`dvf up --agent`),
so a run replays bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

from dvf import rng
from dvf.ticks import Timeline


@dataclass(frozen=True)
class NodeSpec:
    """What a distributor is, fixed for the whole run; an agent's constructor gets it."""

    name: str  # the distributor's id, e.g. "D3"
    index: int  # its index among the grid's distributors (0-based, the order of the grid file)
    n_distributors: int  # distributors of the grid
    neighbours: tuple[str, ...]  # distributors linked to it by a line, ascending index
    neighbour_index: Mapping[str, int]  # neighbour -> its index among the distributors
    lines: tuple[int, ...]  # ids of the lines it sets, ascending
    action_mult: tuple[int, ...]  # place value of each line's request digit in an action (the last line's is 1)
    n_states: int  # its local states: Observation.state is in range(n_states)
    n_actions: int  # 3 ** len(lines): act() answers in range(n_actions)
    v_des_volt: tuple[float, ...]  # per line: the voltage the city at its other end wants [V], 0 if no city
    other_ends: tuple[str, ...]  # per line: the bus at its other end (a city, a provider or a distributor's id)
    max_reward: float  # |reward| is at most this (the largest step cost, with 1 % slack)
    max_value: float  # |value()| must be at most this, max_reward / (1 - gamma): neighbours refuse more
    timeline: Timeline  # ticks, phases and the alpha and epsilon schedules of the run
    seed: int  # the run's root seed
    trial: int  # the run's trial index

    def requests(self, action: int) -> tuple[int, ...]:
        """The per-line requests of an action, ascending line id: -1 halve, 0 same, +1 double (base-3 digits - 1)."""
        return tuple((action // m) % 3 - 1 for m in self.action_mult)

    def action_of(self, requests: tuple[int, ...]) -> int:
        """The action that makes these per-line requests (requests() inverted)."""
        return sum((r + 1) * m for r, m in zip(requests, self.action_mult, strict=True))


@dataclass(frozen=True)
class LineReading:
    """One of the distributor's lines as measured after the last solve."""

    line: int  # the line's id
    other_volt: float  # voltage at the line's other end [V]
    level: int  # its resistor's level (0 = lowest resistance)


@dataclass(frozen=True)
class Observation:
    """What a distributor senses at the observation of `tick` (the plant's `obs` message)."""

    tick: int
    phase: str  # "learn" or "eval": whether the transition into this observation updates (tick - 1 learns)
    state: int  # x', the local state the last transition ended in: what value() is of
    act_state: int  # the state act() acts from: `state`, or a new episode's first state when `reset`
    reset: bool  # a new episode starts at this tick (the resistors were drawn again)
    reward: float | None  # R_i of the transition into `state` (None at tick 0 and after a jump)
    final: bool  # the run's last observation: value() and learn(), no act()
    v_own_volt: float  # the voltage at the distributor's own bus [V]
    lines: tuple[LineReading, ...]  # its lines, ascending id


@dataclass(frozen=True)
class Heard:
    """What a distributor has for learn(): its own terms and its linked neighbours' messages of this tick."""

    own_value: float  # what this agent's value() published at this tick
    own_reward: float  # R_i of the transition (Observation.reward)
    values: Mapping[str, float]  # neighbour -> V_j(x'_j) of this tick, for those linked and heard
    rewards: Mapping[str, float]  # neighbour -> R_j, for the same neighbours
    global_reward: float | None  # sum_i R_i of the transition; given to agents with needs_global_reward


class Draws:
    """The run's counter-based uniforms of one distributor at one tick: the same numbers every time it is asked.

    ``explore``, ``action`` and ``tie`` are the built-in rules' streams (docs/model.md section 8);
    ``uniform(k)`` is the k-th number of the agents' own stream at this tick, for anything else.
    """

    __slots__ = ("tick", "explore", "action", "tie", "_key")

    def __init__(self, tick: int, explore: float, action: float, tie: float, agent_key: Any) -> None:
        self.tick, self.explore, self.action, self.tie, self._key = tick, explore, action, tie, agent_key

    def uniform(self, k: int = 0) -> float:
        """Uniform in [0, 1) at (seed, trial, Stream.AGENT, node, tick, k)."""
        if not 0 <= k < 1 << 32:
            raise ValueError(f"Draws.uniform({k}): k must be in [0, 2**32)")
        return float(rng.uniform_from_key(self._key, self.tick, k))


@runtime_checkable
class Agent(Protocol):
    """A distributor's learning rule: constructed as `Cls(spec: NodeSpec)`, then called in the node's tick order.

    Optional class attributes: ``needs_neighbours`` (default True): learn() waits for the neighbours'
    messages of the tick; ``needs_global_reward`` (default False): Heard.global_reward is given.
    """

    needs_neighbours: ClassVar[bool]
    needs_global_reward: ClassVar[bool]

    def value(self, obs: Observation) -> float:
        """V_i(x'): the finite value of obs.state that the neighbours get at this tick."""
        ...

    def act(self, obs: Observation, draws: Draws) -> int:
        """The action in range(spec.n_actions) taken from obs.act_state (never called at the final observation)."""
        ...

    def learn(self, obs: Observation, heard: Heard) -> None:
        """Learn from the transition of tick obs.tick - 1 into obs (only when that tick learns)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything that shapes later calls: numpy arrays and plain values (int, float, str, bool, lists)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Back to a state_dict(): afterwards every call answers as the saved agent would have."""
        ...


PROTOCOL_METHODS = ("value", "act", "learn", "state_dict", "load_state_dict")


def needs_neighbours(agent: Any) -> bool:
    """Whether learn() waits for the neighbours' messages of its tick (the class's needs_neighbours, default True)."""
    return bool(getattr(agent, "needs_neighbours", True))


def needs_global_reward(agent: Any) -> bool:
    """Whether the agent is given the global reward (needs_global_reward, default False)."""
    return bool(getattr(agent, "needs_global_reward", False))
