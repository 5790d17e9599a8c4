"""The node process: one distributor that senses, acts and learns locally, talking to neighbours only."""

from __future__ import annotations

import functools
import math
import sys
import time

import numpy as np

from dvf import wire
from dvf.checkpoint import FIX_MISMATCH, CheckpointError
from dvf.config import RunConfig
from dvf.engine.agents import make_host
from dvf.errors import RunError
from dvf.lifecycle import HELLO_EVERY_S, Role, serve, serve_group
from dvf.membership import Change
from dvf.session import Service
from dvf.steps import Steps
from dvf.ticks import Timeline, act_and_value
from dvf.transport import TransportConfig
from node_agent import qlearning as ql
from node_agent import registry
from node_agent.agent import TabularAgents, scalar_face, tables_sha256
from node_agent.host import state_sha256
from node_agent.protocol import Observation
from node_agent.weights import Terms, needs_neighbours, row_terms
from plant import spaces, topology
from plant.grid import load_grid

AHEAD_TICKS = 2  # buffer neighbour messages at most this far ahead; further ones are dropped
WAITING_EVERY_S = 2.0  # s between "waiting" logs (the peers not seen yet) while a node waits to start


class Node(Role):
    """A distributor's tick loop: obs(t) -> act and publish -> neighbours' values -> learn t-1.

    Membership: a neighbour takes part from the first tick it is heard at and until its last
    liveliness token goes; each update averages over the neighbours that reported for that tick,
    so F follows the live neighbours (docs/model.md section 5). A node started late, or restarted,
    joins at whatever tick the plant is at, with the table of its checkpoint if it has one.
    """

    ROLE = "node"
    INLINE = True  # a lone node handles each message in the thread it arrives on (dvf.steps.Inline)

    def __init__(self, svc: Service, rc: RunConfig, name: str, batch: GroupBatch | None = None) -> None:
        super().__init__(svc, rc, name, f"node-{name}")
        self.compiled = False  # a batch of one: its kernels interpreted, in a group too (main)
        self.batch = batch  # in a group: its requests and observations go with the group's, a message a tick
        self.name = name
        self.req_key, self.nb_key = self.keys.req(name), self.keys.nb(name)
        g = self.grid = load_grid(rc.grid_file)
        i = self.i = g.node_index(name)
        self.n = g.n_dist
        self.timeline = Timeline(rc.experiment.protocol, rc.experiment.learning)
        self.total_ticks = self.timeline.total  # asked of every message
        self.neighbours = tuple(g.distributors[j] for j in g.neighbours[i])
        self.index = {j: g.node_index(j) for j in self.neighbours}  # neighbour -> distributor index
        self.views = spaces.view_index(g).select(np.array([i]))
        self.lines = tuple(int(g.line_ids[li]) for li in self.views.line)
        self.action_mult = tuple(self.views.action_mult.tolist())  # a request is (a // mult) % 3 - 1
        self._requests_of: dict[int, tuple[int, ...]] = {}  # action -> its requests, as the node takes them
        self.n_states = int(g.n_states[i])
        self.outages = topology.for_grid(g, rc.experiment.outages)
        # What the model allows a neighbour's message to say (docs/model.md section 4): |R_j| is at most
        # the largest step cost, |V_j| at most that over (1 - gamma); 1 % slack for rounding.
        self.max_reward = 1.01 * spaces.max_step_cost(g)
        self.max_value = self.max_reward / (1.0 - rc.experiment.learning.gamma)
        self._linked_at: tuple[int | None, set[str]] = (None, set())
        self._rows: dict[tuple[int, ...], tuple[tuple[tuple[int, ...], tuple[float, ...]], ...]] = {}
        self.member_from: dict[str, int] = {}  # neighbour -> first tick it takes part in
        self._members_changed = 0  # counts changes of member_from (for _expected's kept answer)
        self._expected_at: tuple[tuple[int, int, int] | None, list[str]] = (None, [])
        self.obs: dict[int, wire.Obs] = {}
        self.nb: dict[int, dict[str, wire.Neighbour]] = {}
        self.grw: dict[int, float] = {}
        self.started = False
        self.t: int | None = None  # the tick being processed; None until the first observation
        self.updates = 0
        self.partial_ticks = 0
        self.replay = False  # set when a new plant instance appears mid-run
        self.plant_instance: str | None = None  # the live plant instance this node follows
        self.s_prev: int | None = None  # x_{t-1} and a_{t-1}: the transition the next update is of
        self.a_prev: int | None = None
        self.restored_tick: int | None = None
        self._init_learner(rc, name)

    def _init_learner(self, rc: RunConfig, name: str) -> None:
        """The built-in rule's table (from its checkpoint, if any) and what it hears from whom."""
        g, i = self.grid, self.i
        self.algorithm = rc.agent_of(name)  # a built-in rule here; a user's agent is a UserNode
        self.need_r, self.need_v = needs_neighbours(self.algorithm)
        self.need_g = self.algorithm == "global"
        self.agents = TabularAgents(g.n_states[[i]], g.n_actions[[i]], [i], [rc.trial], self.timeline, self.compiled,
                                    budget_mib=rc.experiment.learning.node_table_budget_mib)
        # The table's ints-and-floats face: a dense one with no numpy per tick, a sparse one (a distributor
        # with many lines) through the kernels. Either way the same bits.
        self.table = scalar_face(self.agents)
        # Exact recovery restores at the orchestrator's rollback instead, from a snapshot every process holds.
        got = None if self.exact else self.ckpt.load(shapes=self.agents.table_shapes())
        if got is not None:
            if not self.agents.accepts(got[0]):
                raise CheckpointError(f"checkpoint {self.ckpt.path}: holds no table of {name}'s shape; {FIX_MISMATCH}")
            self.agents.load_tables(got[0])
            self.restored_tick = int(got[1]["tick"])
            self.updates = int(got[1].get("updates", 0))

    def save_checkpoint(self) -> None:
        """Write the table atomically (exact recovery keeps only its snapshots), after any save still writing."""
        if not self.exact:
            try:
                self.ckpt.wait_saved()
            finally:  # a failed periodic save is reported, but the table is saved first
                self.ckpt.save(self.agents.table_arrays(), tick=-1 if self.t is None else self.t,
                               updates=self.updates)

    def _checkpoint_behind(self) -> None:
        """The periodic checkpoint, written in the background; its log (and digest) once the file is in place.

        What a restart must get back: its restore event repeats this digest.
        """
        tick = self.t
        self.ckpt.save_behind(self.agents.table_arrays(),
                              lambda a: self.svc.log(tick, "checkpoint", q_sha256=tables_sha256(a)),
                              tick=tick, updates=self.updates)

    def _save_snapshot(self) -> None:
        """Snapshot of tick boundary self.t: the table and the transition the next update is of."""
        none = self.s_prev is None
        self.ckpt.save_snapshot(self.t, {**self.agents.table_arrays(),
                                         "s_prev": np.array([[0 if none else self.s_prev]], np.int64),
                                         "a_prev": np.array([[0 if none else self.a_prev]], np.int64)},
                                no_prev=none, updates=self.updates)

    def rollback_to(self, tick: int) -> None:
        """Back to snapshot `tick` (0: a fresh table): the observation of `tick` is the next acted on."""
        if tick == 0:
            self._reset_learner()
            self.s_prev = self.a_prev = None
            self.updates = 0
        else:
            self._load_snapshot(tick)
        self.t = tick
        # A neighbour's value kept from tick `tick` on is what the replay sends again (every message is a
        # pure function of its tick and sender), so it stays. An observation does not: acting on one kept
        # from before would send this tick's request before the plant is back at this tick, and the plant
        # drops a request of a tick it is not collecting (the run would stall there). The plant publishes
        # every observation of the replay again, from `tick` on.
        self.obs = {}
        self.nb = {k: m for k, m in self.nb.items() if k >= tick}
        self.grw = {k: m for k, m in self.grw.items() if k >= tick}
        self.svc.log(tick, "restore", checkpoint_tick=tick, updates=self.updates, q_sha256=self.q_sha256())

    def _reset_learner(self) -> None:
        self.agents.reset_tables()

    def _load_snapshot(self, tick: int) -> None:
        """The table, the transition and the update count of snapshot `tick`."""
        a, meta = self.ckpt.load_snapshot(tick, shapes=self.agents.table_shapes())
        self.agents.load_tables(a)
        self.s_prev, self.a_prev = (None, None) if meta["no_prev"] else (int(a["s_prev"][0, 0]), int(a["a_prev"][0, 0]))
        self.updates = int(meta["updates"])

    def q_sha256(self) -> str:
        """Digest of this node's table (float32 bytes, state-major; sparse: its written rows)."""
        return self.agents.table_sha256()

    # ---- inbox ---------------------------------------------------------------------------------
    def _in_window(self, tick: int) -> bool:
        """Whether a tick is one to keep now; counts stale and future ones as bad."""
        if self.t is None:
            return True
        if tick < self.t:
            self.svc.bad["stale"] += 1
            return False
        if tick > self.t + AHEAD_TICKS:
            self.svc.bad["future"] += 1
            return False
        return True

    def _on_member(self, c: Change) -> None:
        if self.exact:
            return  # a neighbour or plant that is gone is waited for until the orchestrator's recovery
        plants = self.svc.members.live.get("plant/plant", set())
        if c.role == "plant" and len(plants) == 1 and plants != {self.plant_instance}:
            # The plant is a new instance alone (a restart, whichever of its join and its predecessor's
            # leave came first; a duplicate beside it is not): follow it back to its checkpoint's tick.
            if self.plant_instance is not None and self.t is not None:
                self.replay = True
                self.obs.clear()
            self.plant_instance = next(iter(plants))
        if c.role == "node" and c.gone and c.ident in self.member_from:
            del self.member_from[c.ident]
            self._members_changed += 1
            self.svc.log(self.t or 0, "neighbour-left", neighbour=c.ident)

    def _on_ctl(self, m: wire.Control, key: str) -> None:
        if self.on_control(m):
            return
        self.started = True
        self.stopped = self.stopped or m.cmd == "stop"

    def _on_obs(self, m: wire.Obs, key: str) -> None:
        act_state = m.state if m.act_state is None else m.act_state
        if not (0 <= m.state < self.n_states and 0 <= act_state < self.n_states):
            self.svc.bad["bad-state"] += 1
        elif m.reward is not None and abs(m.reward) > self.max_reward:
            self.svc.bad["out-of-range"] += 1
        elif m.tick > self.total_ticks:
            self.svc.bad["future"] += 1
        elif self.t is not None and m.tick < self.t and not self.replay:
            self.svc.bad["stale"] += 1
        else:
            # Any newer tick is kept: a node that fell behind (or just joined) catches up to it.
            self.obs[m.tick] = m

    def _on_reward(self, m: wire.GlobalReward, key: str) -> None:
        if abs(m.reward) > self.max_reward:
            self.svc.bad["out-of-range"] += 1
        elif self._in_window(m.tick):
            self.grw[m.tick] = m.reward

    def _on_neighbour(self, m: wire.Neighbour, key: str) -> None:
        if m.sender not in self.neighbours:
            self.svc.bad["unknown-sender"] += 1
            return
        if (m.value is not None and abs(m.value) > self.max_value) or (m.reward is not None
                                                                       and abs(m.reward) > self.max_reward):
            self.svc.bad["out-of-range"] += 1  # no such value or reward in this model; it would poison the table
            return
        if m.tick > self.total_ticks:
            self.svc.bad["future"] += 1
            return
        if self.t is not None and m.tick < self.t and not 0 < m.tick <= self.timeline.protocol.learn_steps:
            return  # late, but no update ever needed it (tick 0, evaluation)
        if not self._in_window(m.tick):
            return
        # Joining is decided only by a message within the window (before the start, presence decides):
        # a forged far-future tick must not change whom this node waits for.
        if self.t is not None and m.sender not in self.member_from and self.svc.members.alive(f"node/{m.sender}"):
            self.member_from[m.sender] = m.tick
            self._members_changed += 1
            if m.tick > 0:
                self.svc.log(self.t, "neighbour-joined", neighbour=m.sender, first_tick=m.tick)
        self.nb.setdefault(m.tick, {})[m.sender] = m

    # ---- who takes part --------------------------------------------------------------------------
    def _linked(self, tick: int) -> set[str]:
        """Neighbours joined to this node by a line in service at `tick` (scheduled outages)."""
        # Asked on every inbox item while waiting, so keep the answer of the last tick asked.
        if self._linked_at[0] != tick:
            linked = set(self.neighbours)
            if self.outages:
                row = topology.adjacency(self.grid, topology.in_service(self.grid, self.outages, tick))[self.i]
                linked = {self.grid.distributors[j] for j in np.flatnonzero(row)}
            self._linked_at = (tick, linked)
        return self._linked_at[1]

    def _terms_in(self, t: int) -> bool:
        """Whether every expected neighbour's message of tick t is here (asked on each inbox item while waiting)."""
        got = self.nb.get(t, {})
        return all(j in got for j in self._expected(t))

    def _expected(self, t: int) -> list[str]:
        """Neighbours whose terms for the update at tick t are awaited: linked, live, joined by then.

        Asked on each inbox item while waiting: the answer is kept until the tick or the membership changes.
        """
        key = (t, id(self.member_from), self._members_changed)
        if self._expected_at[0] != key:
            linked, joined = self._linked(t - 1), self.member_from
            self._expected_at = (key, [j for j in self.neighbours if j in linked and j in joined and joined[j] <= t])
        return self._expected_at[1]

    # ---- the run -------------------------------------------------------------------------------
    def start(self) -> Steps:
        """Subscribe, announce, meet the orchestrator, the plant and every neighbour, join at the plant's tick."""
        svc, keys = self.svc, self.keys
        svc.route(keys.obs(self.name), wire.Obs, "plant", self._on_obs)
        if self.need_r or self.need_v:
            for j in self.neighbours:
                svc.route(keys.nb(j), wire.Neighbour, "@key", self._on_neighbour)
        if self.need_g:
            svc.route(keys.reward, wire.GlobalReward, "plant", self._on_reward)
        svc.route(keys.ctl, wire.Control, "orchestrator", self._on_ctl)
        svc.watch_members(self._on_member)
        if self.batch is None:
            svc.publisher(self.req_key)
        else:
            self.batch.declare(svc, self.name)
        svc.publisher(self.nb_key)
        svc.announce()
        if self.exact:
            # Every neighbour takes part from tick 0 to the end; the run starts by the orchestrator's first
            # recovery (to tick 0, or to the snapshots of a resumed run): _meet_peers ends by its hold.
            self.member_from = dict.fromkeys(self.neighbours, 0)
        if not (yield from self._meet_peers()):
            return False
        # Neighbours present at the start take part from tick 0.
        for j in self.neighbours:
            if svc.members.alive(f"node/{j}"):
                self.member_from[j] = 0
                self._members_changed += 1
        if not (yield from self._wait_or_give_up(lambda: bool(self.obs), "the first observation from the plant")):
            return False
        self.t = max(self.obs)  # a late joiner starts at the plant's newest tick
        if self.t > 0:
            svc.log(self.t, "joined")
        return True

    def peers(self) -> list[str]:
        """The orchestrator, the plant and this node's neighbours."""
        return ["orchestrator/orchestrator", "plant/plant", *(f"node/{j}" for j in self.neighbours)]

    def _meet_peers(self) -> Steps:
        """Say ready once the orchestrator, the plant and every neighbour are seen, until the run starts.

        Their subscriptions, declared before their tokens, are then known here, so nothing published
        from now on is lost.
        """
        svc = self.svc
        needed = self.peers()
        deadline, last, said_ready = time.monotonic() + self.rc.give_up_s, 0.0, False
        last_waiting = time.monotonic()
        while not self.stopped:
            unseen = [w for w in needed if not svc.members.alive(w)]
            if unseen and time.monotonic() - last_waiting > WAITING_EVERY_S:
                # For the orchestrator's start-timeout line: this node is linked but waits for these.
                svc.log(0, "waiting", missing=unseen[:8])
                last_waiting = time.monotonic()
            if not unseen and not self.duplicate():
                if not said_ready and self.restored_tick is not None:
                    svc.log(0, "restore", checkpoint_tick=self.restored_tick, updates=self.updates,
                            q_sha256=self.q_sha256())
                if not said_ready or time.monotonic() - last > HELLO_EVERY_S:
                    self.hello(0, "ready")
                    said_ready, last = True, time.monotonic()
                if (self.started or self.obs) and not self.exact:
                    return True
            if time.monotonic() > deadline:
                missing = [w for w in needed if not svc.members.alive(w)]
                raise RunError(f"node {self.name}: no start after {self.rc.give_up_s:g} s"
                               + (f" (never saw {', '.join(missing)})" if missing else "")
                               + "; start every process of the run with the same --run-id and --connect")
            yield 0.05
        return False

    def _wait_or_give_up(self, ready, what: str) -> Steps:
        """wait() for `what` up to the run's give-up time; RunError if it never comes (False if stopped).

        `what` may name the tick waited at as {t}: it is formatted only if the wait gives up.
        """
        if (yield from self.wait_steps(ready, self.rc.give_up_s)):
            return True
        if self.stopped:
            return False
        raise RunError(f"node {self.name}: no {what.format(t=self.t)} for {self.rc.give_up_s:g} s at tick {self.t}; "
                       f"is the plant (or the orchestrator) alive? restart it with its argv from pids.json")

    def _next_observation(self) -> Steps:
        """The observation to act on next (following a plant that skipped ahead or went back), or None if stopped."""
        if self.exact:  # tick by tick, never a jump
            if not (yield from self._wait_or_give_up(lambda: self.t in self.obs, "observation of tick {t}")):
                return None
            if self.need_g and self.s_prev is not None and self.timeline.learns(self.t - 1) \
                    and not (yield from self._wait_or_give_up(lambda: self.t in self.grw,
                                                              "global reward of tick {t}")):
                return None
            return self.obs.pop(self.t)
        if not (yield from self._wait_or_give_up(lambda t=self.t: bool(self.obs) and (self.replay
                                                                                      or max(self.obs) >= t),
                                                 "observation of tick {t} or later")):
            return None
        t = max(self.obs)
        if t != self.t:
            # The plant went on without us (we lagged or were held), or a restarted plant went
            # back to its checkpoint: no transition spans the jump.
            self.svc.log(t, "rewind" if t < self.t else "skipped", ticks=t - self.t)
            self.s_prev = self.a_prev = None
            self.t = t
        self.replay = False
        learning = self.s_prev is not None and self.timeline.learns(t - 1)
        if self.need_g and learning and not (yield from self._wait_or_give_up(
                lambda: t in self.grw, "global reward of tick {t}")):
            return None
        return self.obs.pop(t)

    def _act(self, o: wire.Obs) -> tuple[int, int | None, float]:
        """Act from the observation and publish the request and V(x'); returns (s_act, a, V(x'))."""
        t = o.tick
        s_next, s_reset = o.state, o.act_state
        a, v_next = act_and_value(self.table, t, s_next, s_reset, o.final)
        if not math.isfinite(v_next):  # cannot happen with range-checked inputs; never let one spread
            raise RunError(f"node {self.name}: its table holds a non-finite value at tick {t}; "
                           f"delete its checkpoint and start it again")
        self._publish(o, a, v_next)
        return (s_next if s_reset is None else s_reset), a, v_next

    def _publish(self, o: wire.Obs, a: int | None, v_next: float | None) -> None:
        """The request of action `a` (none at the final observation) and V(x') with R_i, to the neighbours."""
        keys, t = self.keys, o.tick
        if a is not None:
            requests = self._requests_of.get(a)
            if requests is None:  # spaces.requests of one node, for each action it takes
                requests = self._requests_of[a] = tuple((a // m) % 3 - 1 for m in self.action_mult)
            self._send_request(wire.make(wire.Request, keys.run, t, self.name, lines=self.lines, requests=requests))
        self.svc.put(self.nb_key, wire.make(wire.Neighbour, keys.run, t, self.name, value=v_next, reward=o.reward))

    def _send_request(self, req: wire.Request) -> None:
        """A request on this node's key, or into its group's batch."""
        if self.batch is None:
            self.svc.put(self.req_key, req)
        else:
            self.batch.add(req)

    def ticks(self) -> Steps:
        """Follow the plant tick by tick until the final observation or a stop."""
        every = self.rc.checkpoint_every
        while True:
            o = yield from self._next_observation()
            if o is None:
                return
            t = o.tick
            s_act, a, v_next = self._act(o)
            if self._learns(o):
                yield from self._learn(t, o.reward, v_next, o.final)
            for inbox in (self.obs, self.nb, self.grw):
                if inbox and min(inbox) <= t:
                    for k in [k for k in inbox if k <= t]:
                        del inbox[k]
            if o.final:
                return
            self.s_prev, self.a_prev = s_act, a
            self.t = t + 1
            if every and self.t % every == 0 and self.exact:
                self._save_snapshot()
                self.svc.log(self.t, "checkpoint", q_sha256=self.q_sha256())
            elif every and self.t % every == 0:
                self._checkpoint_behind()

    def _learns(self, o: wire.Obs) -> bool:
        """Whether the observation just acted on ends a transition to learn (the tick before learns)."""
        return self.s_prev is not None and self.timeline.learns(o.tick - 1) and o.reward is not None

    def stop(self) -> int:
        """Bye, with the table's digest, the update counts, the bad messages and the CPU used."""
        self.svc.log(self.t or 0, "bye", q_sha256=self.q_sha256(), updates=self.updates,
                     partial_ticks=self.partial_ticks, bad=dict(self.svc.bad), **self.usage())
        return 0

    def _weight_rows(self, reported: tuple[int, ...]) -> tuple[Terms, Terms]:
        """weights.row_terms over the neighbours that reported; a few sets in a whole run, so kept."""
        rows = self._rows.get(reported)
        if rows is None:
            rows = self._rows[reported] = row_terms(self.algorithm, self.i, reported, self.n,
                                                    self.rc.experiment.learning.f_self_weight)
        return rows

    def _learn(self, t: int, r_own: float, v_own: float, final: bool = False) -> Steps:
        """Update Q[x_{t-1}, a_{t-1}] once the neighbour terms of tick t are here (or time out).

        The orchestrator's stop at the end of the run may come before the last tick's terms (they are
        on their way): the last update still waits for them, as the engine has them.
        """
        yield from self._await_terms(t, final)
        linked = self._linked(t - 1)
        # F over the linked neighbours that reported for this tick (all of them in a clean run); one whose
        # agent is out sends no value (None) and counts as one that did not report.
        by_index = {self.index[j]: m for j, m in self.nb.get(t, {}).items() if j in linked and m.value is not None}
        (r_cols, wr), (v_cols, wv) = self._weight_rows(tuple(sorted(by_index)))
        if self.algorithm == "global":
            reward_term = self.grw.pop(t)
        else:
            r_vec = [r_own if k == self.i else _reward(by_index.get(k)) for k in r_cols]
            reward_term = ql.weighted_sum_one(wr, r_vec)
        v_vec = [v_own if k == self.i else (0.0 if (m := by_index.get(k)) is None else m.value) for k in v_cols]
        value_term = ql.weighted_sum_one(wv, v_vec)
        self.table.learn(t - 1, self.s_prev, self.a_prev, reward_term, value_term)
        self.updates += 1

    def _await_terms(self, t: int, final: bool) -> Steps:
        """Wait for the expected neighbours' messages of tick t, up to the tick timeout (exact: the give-up time)."""
        if self.need_r or self.need_v:
            # Exact recovery never updates with a term missing: a neighbour that is gone is waited for.
            complete = yield from self.wait_steps(functools.partial(self._terms_in, t),
                                                  self.rc.give_up_s if self.exact else self.rc.tick_timeout_s,
                                                  stoppable=not final)
            if not complete and self.exact and not self.stopped:
                raise RunError(f"node {self.name}: no value of tick {t} from "
                               f"{', '.join(j for j in self._expected(t) if j not in self.nb.get(t, {}))} "
                               f"for {self.rc.give_up_s:g} s; restart it with its argv from pids.json")
            if not complete:
                self.partial_ticks += 1
                self.svc.log(t, "timeout", missing=[j for j in self._expected(t) if j not in self.nb.get(t, {})])


class UserNode(Node):
    """A distributor whose agent is the user's (--agent NAME): AgentHost's calls in the node's tick order.

    What it hears is what the built-in rules hear: its linked neighbours' V_j and R_j of the tick (those
    that reported, and not out), and the global reward if the agent asks for it. An agent that faults is
    out from that tick on: the node holds its lines (a request of zeros) and publishes no value, and the
    orchestrator stops the run if it was started with --on-agent-fault stop.
    """

    INLINE = False  # the user's code runs in the main thread: a slow agent never holds Zenoh's receiving one

    def _init_learner(self, rc: RunConfig, name: str) -> None:
        self.algorithm = rc.agent_of(name)
        self.host = make_host(self.grid, self.i, self.algorithm, self.timeline, rc.experiment.protocol.seed,
                              rc.trial, rc.tick_timeout_s, rc.on_agent_fault, raises=False)
        self.stop_on_fault = rc.on_agent_fault == "stop"
        self.need_r = self.need_v = self.host.needs_neighbours
        self.need_g = self.host.needs_global_reward
        self.fault_logged = False
        self._obs_now: Observation | None = None
        self._holds = (0,) * len(self.lines)
        got = None if self.exact else self.ckpt.load()
        if got is not None:
            try:
                self.host.load_state(*got)
            except Exception as e:  # noqa: BLE001 - the user's load_state_dict, on a file of theirs
                raise CheckpointError(f"checkpoint {self.ckpt.path}: agent {self.algorithm} of {name} cannot load it "
                                      f"({type(e).__name__}: {e}); {FIX_MISMATCH}") from None
            self.restored_tick = int(got[1]["tick"])
            self.updates = int(got[1].get("updates", 0))

    def _state(self) -> tuple[dict[str, np.ndarray], dict]:
        """The agent's state as checkpoint arrays and meta; RunError naming the fix if it cannot be saved."""
        try:
            return self.host.state_arrays()
        except Exception as e:  # noqa: BLE001 - the user's state_dict
            raise RunError(f"node {self.name}: agent {self.algorithm}'s state_dict() cannot be saved "
                           f"({type(e).__name__}: {e}); make it return arrays and plain values "
                           f"(dvf check-agent {self.algorithm})") from None

    def save_checkpoint(self) -> None:
        """The agent's state_dict (and the host's), as the built-in node saves its table."""
        if not self.exact:
            try:
                self.ckpt.wait_saved()
            finally:
                arrays, meta = self._state()
                self.ckpt.save(arrays, tick=-1 if self.t is None else self.t, updates=self.updates, **meta)

    def _checkpoint_behind(self) -> None:
        tick, (arrays, meta) = self.t, self._state()
        digest = state_sha256(arrays, meta)
        self.ckpt.save_behind(arrays, lambda a: self.svc.log(tick, "checkpoint", q_sha256=digest),
                              tick=tick, updates=self.updates, **meta)

    def _save_snapshot(self) -> None:
        arrays, meta = self._state()
        self.ckpt.save_snapshot(self.t, arrays, no_prev=self.s_prev is None, updates=self.updates, **meta)

    def _reset_learner(self) -> None:
        self.host.reset()
        self.fault_logged = False

    def _load_snapshot(self, tick: int) -> None:
        arrays, meta = self.ckpt.load_snapshot(tick)
        self.host.load_state(arrays, meta)
        self.fault_logged = self.host.fault is not None
        self.s_prev = self.a_prev = None if meta["no_prev"] else 0  # the agent keeps its own transition
        self.updates = int(meta["updates"])

    def q_sha256(self) -> str:
        """Digest of the agent's state (host.state_sha256); zeros if its state_dict fails."""
        try:
            return self.host.state_sha256()
        except Exception:  # noqa: BLE001 - the user's state_dict; the checkpoint names the cause
            return "0" * 64  # the bye still says something of the schema's shape; the cause went to stderr

    def _act(self, o: wire.Obs) -> tuple[int, int | None, float | None]:
        obs = self._obs_now = self.host.observation(o.tick, o.state, o.act_state, o.reward, o.final,
                                                    o.v_own_volt, o.lines)
        a, v_next = self.host.step(obs)
        self._note_fault(o.tick)
        if a is None and not o.final:
            # Out: its lines are held, said explicitly so that the plant need not wait for the tick timeout.
            self._send_request(wire.make(wire.Request, self.keys.run, o.tick, self.name, lines=self.lines,
                                         requests=self._holds))
        self._publish(o, a, v_next)
        return obs.act_state, (0 if a is None else a), v_next

    def _on_neighbour(self, m: wire.Neighbour, key: str) -> None:
        if self.host.fault is None:  # an agent that is out learns nothing: what it would hear is not kept
            super()._on_neighbour(m, key)

    def _learns(self, o: wire.Obs) -> bool:
        return self.s_prev is not None and self._obs_now is not None and self.host.wants_learn(self._obs_now)

    def _learn(self, t: int, r_own: float, v_own: float | None, final: bool = False) -> Steps:
        yield from self._await_terms(t, final)
        linked, got = self._linked(t - 1), self.nb.get(t, {})
        values, rewards = {}, {}
        for j in self.neighbours:  # in the grid's order, as the in-process run hands them
            m = got.get(j)
            if m is not None and j in linked and m.value is not None:
                values[j], rewards[j] = m.value, _reward(m)
        g_reward = self.grw.pop(t, None) if self.need_g else None
        self.host.learn(self._obs_now, v_own, values, rewards, g_reward)
        self._note_fault(t)
        self.updates += 1

    def _note_fault(self, tick: int) -> None:
        """Say once that the agent is out: an event (the orchestrator stops a stop-on-fault run) and a stderr line."""
        if self.host.fault is None or self.fault_logged:
            return
        self.fault_logged = True
        self.svc.log(tick, "agent-fault", agent=self.algorithm[:200], line=self.host.fault[:500],
                     stop=self.stop_on_fault)
        print(f"dvf node: {self.host.fault}", file=sys.stderr, flush=True)

    def stop(self) -> int:
        """Bye, with the agent's state digest and the time its calls took."""
        calls = {k: {"calls": c, "seconds": round(s, 6)} for k, (c, s) in self.host.calls.items()}
        self.svc.log(self.t or 0, "bye", q_sha256=self.q_sha256(), updates=self.updates,
                     partial_ticks=self.partial_ticks, bad=dict(self.svc.bad), agent=self.algorithm[:200],
                     agent_calls=calls, **({"agent_fault": self.host.fault[:500]} if self.host.fault else {}),
                     **self.usage())
        return 0


def node_class(rc: RunConfig, name: str) -> type[Node]:
    """The node of a distributor: a built-in rule's, or a UserNode for the agent --agent gave it."""
    return Node if registry.is_builtin(rc.agent_of(name)) else UserNode


class GroupBatch:
    """A node group's messages of a tick as one: its distributors' requests (reqs) and observations (obss).

    One sample instead of one per distributor: receiving (a Zenoh thread into Python) and putting cost
    per sample, not per byte. The requests go once every distributor has asked, or when the group's
    inbox runs dry (serve_group's idle), so a distributor that lags never holds the others' back. The
    plant sends the next observations of the distributors whose requests came so in one obss, which
    the group's hub hands out to each (Hub.subscribe_batch); every other one comes on its own key.
    """

    def __init__(self, group: str, size: int) -> None:
        self.group, self.size = group, size
        self.pending: dict[int, dict[str, wire.Request]] = {}  # tick -> sender -> its request
        self.owners: dict[str, int] = {}  # distributor -> its service in the group (for the obss)
        self._svc: Service | None = None

    def declare(self, svc: Service, name: str) -> None:
        """Called by each distributor's start (after its routes): the batch's publisher and subscriber, once."""
        self.owners[name] = svc.owner
        if self._svc is None:
            self._svc = svc
            svc.publisher(svc.keys.reqs(self.group))
            if svc.hub is not None:
                svc.hub.subscribe_batch(svc.keys.obss(self.group), wire.Observations, "plant", self.owners)

    def add(self, req: wire.Request) -> None:
        """Queue a distributor's request; send the tick's once all are in.

        A second request of one distributor for one tick (it went back, say, to a plant restarted)
        goes after the first, as its own message would have: what is queued is sent first.
        """
        if req.sender in self.pending.get(req.tick, ()):
            self.flush()
        got = self.pending.setdefault(req.tick, {})
        got[req.sender] = req
        if len(got) == self.size:
            self.flush()

    def flush(self) -> None:
        """Send every queued request, a message per tick."""
        if not self.pending or self._svc is None:
            return
        keys, pending = self._svc.keys, self.pending
        self.pending = {}
        for tick in sorted(pending):
            got = list(pending[tick].values())
            self._svc.put(keys.reqs(self.group), wire.Requests(
                keys.run, tick, self.group, nodes=tuple(m.sender for m in got),
                lines=tuple(m.lines for m in got), requests=tuple(m.requests for m in got)))


def _reward(m: wire.Neighbour | None) -> float:
    """A neighbour's reward term (0 when absent: its weight is 0 then)."""
    return 0.0 if m is None or m.reward is None else m.reward


def main(tc: TransportConfig, rc: RunConfig, names: list[str]) -> int:
    """Run distributors of a distributed run: one (`dvf node --id D1`) or several in one process (`--id D1,D2`).

    Every node runs its kernels interpreted, in a group too: compiled (and with dense tables) a group
    would take somewhat less CPU, but numba's LLVM adds to the memory of every process that maps it
    (docs/large-grids.md; figures in docs/performance.md).
    """
    if len(names) == 1:
        cls = node_class(rc, names[0])
        return serve(lambda svc: cls(svc, rc, names[0]), tc, rc, "node", names[0], f"node-{names[0]}",
                     inline=cls.runs_inline())
    group = f"{names[0]}-{names[-1]}"
    batch = GroupBatch(group, len(names))
    return serve_group(lambda svc, name: node_class(rc, name)(svc, rc, name, batch=batch), tc, rc, "node", names,
                       f"node-{group}", idle=batch.flush)
