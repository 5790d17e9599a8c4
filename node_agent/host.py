"""A distributor's agent as the node's tick drives it: the protocol's calls in tick order, faults caught, its state.

The in-process runner (dvf/engine/agents.py) and a node process (node_agent/service.py) both hold an
AgentHost per distributor and call it the same way, so the same seed gives the same calls and answers.
An agent that raises, answers out of range or takes longer than the tick timeout is out from that
tick on: its distributor holds its lines and publishes no value (`continue`), or the run stops (`stop`).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from dvf import rng
from dvf.errors import DvfError
from node_agent.protocol import Draws, Heard, LineReading, NodeSpec, Observation, needs_global_reward, needs_neighbours

DRAW_BLOCK = 256  # ticks of the three acting streams computed at once
ARRAY_PREFIX = "agent/"  # checkpoint array names of the agent's state_dict arrays
STREAMS = (rng.Stream.EXPLORE, rng.Stream.ACTION, rng.Stream.TIE)


class AgentFault(DvfError):
    """An agent that raised, answered out of range or overran the tick timeout, with --on-agent-fault stop."""


class AgentHost:
    """One distributor's agent: observations in, (action, value) out, learn with what was heard; faults contained."""

    def __init__(self, name: str, make: Callable[[], Any], spec: NodeSpec, tick_timeout_s: float,
                 on_fault: str = "continue", raises: bool = True) -> None:
        self.agent_name, self.spec, self._make = name, spec, make
        # raises False: a node process reports a stop-on-fault through the orchestrator instead of raising
        self.tick_timeout_s, self.on_fault, self.raises = tick_timeout_s, on_fault, raises
        self.agent = make()
        self.needs_neighbours = needs_neighbours(self.agent)
        self.needs_global_reward = needs_global_reward(self.agent)
        self.fault: str | None = None  # the fault's line once the agent is out
        self.fault_tick: int | None = None
        self.has_prev = False  # the last observation was acted on: the next one ends a transition
        self.calls = {"value": [0, 0.0], "act": [0, 0.0], "learn": [0, 0.0]}  # method -> [calls, seconds]
        self._keys = rng.key(spec.seed, spec.trial, np.array(STREAMS), spec.index)
        self._agent_key = rng.key(spec.seed, spec.trial, rng.Stream.AGENT, spec.index)
        self._u_t0, self._u = -1, []

    # ---- the tick --------------------------------------------------------------------------------------------
    def observation(self, tick: int, state: int, act_state: int | None, reward: float | None, final: bool,
                    v_own_volt: float, lines) -> Observation:
        """The agent's Observation of one obs message's fields (lines: (line id, other end's voltage, level))."""
        tl = self.spec.timeline
        return Observation(tick, tl.phase(tick - 1) if tick > 0 else "learn", state,
                           state if act_state is None else act_state, act_state is not None, reward, final,
                           v_own_volt, tuple(LineReading(int(a), float(b), int(c)) for a, b, c in lines))

    def draws(self, tick: int) -> Draws:
        """The run's uniforms of this distributor at `tick` (its three acting streams, a block at a time)."""
        k = tick - self._u_t0
        if self._u_t0 < 0 or not 0 <= k < len(self._u):
            self._u_t0, k = tick, 0
            self._u = rng.uniform_ticks(self._keys, tick, DRAW_BLOCK, False).tolist()
        u = self._u[k]
        return Draws(tick, u[0], u[1], u[2], self._agent_key)

    def step(self, obs: Observation) -> tuple[int | None, float | None]:
        """value() then act(): (the action, None at the final observation or when out; V(x'), None when out)."""
        if self.fault is not None:
            return None, None
        v = self._call("value", obs.tick, self.agent.value, obs)
        if self.fault is not None:
            return None, None
        if not _is_number(v) or not math.isfinite(float(v)) or abs(float(v)) > self.spec.max_value:
            return self._out(obs.tick, f"answered value() = {v!r}, not a finite number within the model's bound "
                                       f"+-{self.spec.max_value:.6g}")
        v = float(v)
        if obs.final:
            return None, v
        a = self._call("act", obs.tick, self.agent.act, obs, self.draws(obs.tick))
        if self.fault is not None:
            return None, None
        if not _is_int(a) or not 0 <= int(a) < self.spec.n_actions:
            return self._out(obs.tick, f"answered act() = {a!r}, not an action in range({self.spec.n_actions})")
        self.has_prev = True
        return int(a), v

    def wants_learn(self, obs: Observation) -> bool:
        """Whether this observation ends a transition to learn from (the tick before learns, the agent is in)."""
        return (self.fault is None and self.has_prev and obs.reward is not None
                and self.spec.timeline.learns(obs.tick - 1))

    def learn(self, obs: Observation, own_value: float, values: Mapping[str, float], rewards: Mapping[str, float],
              global_reward: float | None) -> None:
        """Have the agent learn from the terms heard at this tick (linked neighbours that reported; its own)."""
        heard = Heard(own_value, float(obs.reward), values, rewards,
                      global_reward if self.needs_global_reward else None)
        self._call("learn", obs.tick, self.agent.learn, obs, heard)

    def forget_transition(self) -> None:
        """No transition spans a jump of the plant (a node that lagged, a plant restarted): the next is not learned."""
        self.has_prev = False

    def _call(self, method: str, tick: int, fn, *args) -> Any:
        """fn(*args), timed; a raise or an overrun puts the agent out (its answer is not used)."""
        t0 = time.perf_counter()
        try:
            out = fn(*args)
        except Exception as e:  # noqa: BLE001 - any error of the user's code is contained and named
            self._out(tick, f"raised {type(e).__name__}: {e} in {method}()")
            return None
        dt = time.perf_counter() - t0
        c = self.calls[method]
        c[0] += 1
        c[1] += dt
        if dt > self.tick_timeout_s:
            self._out(tick, f"took {dt:.2f} s in {method}(), more than the tick timeout of {self.tick_timeout_s:g} s")
            return None
        return out

    def _out(self, tick: int, what: str) -> tuple[None, None]:
        """Put the agent out at `tick`: the one line saying so, kept in `fault`; AgentFault if the run stops."""
        then = ("the run stops (--on-agent-fault stop)" if self.on_fault == "stop" else
                f"{self.spec.name} holds its lines from here on (--on-agent-fault stop ends the run instead)")
        self.fault = f"agent {self.agent_name} of {self.spec.name} {what} at tick {tick}; {then}"
        self.fault_tick = tick
        if self.on_fault == "stop" and self.raises:
            raise AgentFault(self.fault)
        return None, None

    # ---- state -----------------------------------------------------------------------------------------------
    def state_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """The agent's state_dict as checkpoint arrays and JSON meta, with the host's own; ValueError if it is not."""
        arrays, plain = split_state(self.agent.state_dict())
        meta = {"agent_state": plain, "agent": self.agent_name, "has_prev": self.has_prev, "fault": self.fault,
                "fault_tick": self.fault_tick}
        return arrays, meta

    def load_state(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        """Back to state_arrays() (a checkpoint or a snapshot)."""
        self.agent.load_state_dict(join_state(arrays, meta.get("agent_state", {})))
        self.has_prev = bool(meta.get("has_prev"))
        self.fault, self.fault_tick = meta.get("fault"), meta.get("fault_tick")

    def reset(self) -> None:
        """A fresh agent, as at tick 0 (exact recovery's rollback to the start)."""
        self.agent = self._make()
        self.has_prev, self.fault, self.fault_tick = False, None, None

    def state_sha256(self) -> str:
        """Digest of the agent's state: its arrays' bytes in name order, then its plain values as JSON."""
        return state_sha256(*self.state_arrays())


def split_state(state: Any) -> tuple[dict[str, np.ndarray], dict]:
    """A state_dict as (arrays named agent/KEY, the plain values); ValueError naming a value that is neither."""
    if not isinstance(state, dict):
        raise ValueError(f"state_dict() returned a {type(state).__name__}, not a dict")
    arrays, plain = {}, {}
    for k, v in state.items():
        if not isinstance(k, str):
            raise ValueError(f"state_dict() key {k!r} is not a str")
        if isinstance(v, np.ndarray):
            arrays[ARRAY_PREFIX + k] = v.copy()  # a save behind the ticks must not see the agent's next writes
        else:
            try:
                json.dumps(v, allow_nan=False)
            except (TypeError, ValueError) as e:
                raise ValueError(f"state_dict()[{k!r}] is neither a numpy array nor a plain JSON value ({e})") from None
            plain[k] = v
    return arrays, plain


def join_state(arrays: dict[str, np.ndarray], plain: dict) -> dict[str, Any]:
    """split_state inverted: the state_dict a checkpoint's arrays and meta hold."""
    return {**plain, **{k[len(ARRAY_PREFIX):]: v for k, v in arrays.items() if k.startswith(ARRAY_PREFIX)}}


def state_sha256(arrays: dict[str, np.ndarray], meta: dict) -> str:
    """SHA-256 of a split state: each array's name, dtype, shape and bytes in name order, then the meta as JSON."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))
