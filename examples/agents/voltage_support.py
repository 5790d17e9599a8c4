"""A voltage-support rule with no learning: each distributor sets its lines from what it measures.

The baseline a power engineer would set the learners against (docs/agents.md walks through it). Run it
on every distributor, or on one beside the learners, from the checkout's root:

    dvf check-agent examples/agents/voltage_support.py:VoltageSupport
    dvf experiment --grid B --agent examples/agents/voltage_support.py:VoltageSupport --trials 10
    dvf up --grid B --agent examples/agents/voltage_support.py:VoltageSupport --out runs/vs
    dvf up --grid B --agent dvf --agent D3=examples/agents/voltage_support.py:VoltageSupport --out runs/vs-d3
"""

from __future__ import annotations

from typing import Any

from node_agent.protocol import Draws, Heard, NodeSpec, Observation

HALVE, SAME, DOUBLE = -1, 0, 1


class VoltageSupport:
    """Halve a line's resistance when a city is short, double a city's line when it has voltage to spare.

    City lines: halve when the city is below v_des, double when it would still have v_des after, else
    hold. Lines without a city: halve those fed from a higher voltage (upstream) while a city of its
    own is short, else hold; so a short distributor pulls its supply in, and the other end's hold
    lets it (the plant moves a shared line by the sign of the two requests).
    """

    needs_neighbours = False  # it never learns, so its node need not wait for the neighbours' messages

    def __init__(self, spec: NodeSpec) -> None:
        self.spec = spec
        self.gamma = spec.timeline.learning.gamma

    def value(self, obs: Observation) -> float:
        """The discounted shortfall of its own cities if today's readings went on: -shortfall / (1 - gamma)."""
        short_volt = sum(max(0.0, v_des - line.other_volt)
                         for v_des, line in zip(self.spec.v_des_volt, obs.lines, strict=True) if v_des > 0)
        # Within the bound the neighbours accept (own shortfall is within max_reward, so it never binds in a run).
        return max(-self.spec.max_value, -short_volt / (1.0 - self.gamma))

    def act(self, obs: Observation, draws: Draws) -> int:
        """One request per line, in the spec's line order (draws unused: the rule is deterministic)."""
        if obs.reset:  # the readings are of the episode that ended; the resistors were just drawn again
            return self.spec.action_of((SAME,) * len(self.spec.lines))
        pairs = list(zip(self.spec.v_des_volt, obs.lines, strict=True))
        short = any(v_des > 0 and line.other_volt < v_des for v_des, line in pairs)
        return self.spec.action_of(tuple(
            self._city_request(v_des, line.other_volt, obs.v_own_volt) if v_des > 0
            else (HALVE if short and line.other_volt > obs.v_own_volt else SAME)
            for v_des, line in pairs))

    @staticmethod
    def _city_request(v_des_volt: float, v_city_volt: float, v_own_volt: float) -> int:
        """A city line's request: halve when short, double when the city would still have v_des after it."""
        if v_city_volt < v_des_volt:
            return HALVE  # less resistance in series with the load: more of the bus voltage reaches the city
        if v_city_volt <= 0 or v_own_volt <= 0:
            return SAME
        # The city is a divider V_city = V_own * R_load / (R_load + r); so r / R_load = V_own / V_city - 1, and
        # with r doubled (V_own held) the city would get V_own / (1 + 2 r / R_load).
        after_volt = v_own_volt / (1.0 + 2.0 * (v_own_volt / v_city_volt - 1.0))
        return DOUBLE if after_volt >= v_des_volt else SAME

    def learn(self, obs: Observation, heard: Heard) -> None:
        """Nothing: the rule is fixed."""

    def state_dict(self) -> dict[str, Any]:
        """Nothing to save: every answer is a function of the observation."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to load."""
