"""The node process: one distributor that senses, acts and learns locally, talking to neighbours only."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np

from dvf import checkpoint, wire
from dvf.service import Service, Stop, cpu_seconds, install_signal_handlers, run_profiled, thread_cpu_seconds
from dvf.transport import TransportConfig
from node_agent.agent import TabularAgents
from node_agent.qlearning import weighted_sum
from node_agent.weights import needs_neighbours, weight_rows
from orchestrator.config import RunConfig
from plant import spaces, topology
from plant.grid import load_grid

HELLO_EVERY_S = 0.5
AHEAD_TICKS = 2  # buffer neighbour messages at most this far ahead; further ones are dropped


class Node:
    """A distributor's tick loop: obs(t) -> act and publish -> neighbours' values -> learn t-1.

    Membership: a neighbour takes part from the first tick it is heard at and until its last
    liveliness token goes; each update averages over the neighbours that reported for that tick,
    so F follows the live neighbours (SPEC section 5). A node started late, or restarted, joins at
    whatever tick the plant is at, with the table of its checkpoint if it has one.
    """

    def __init__(self, svc: Service, rc: RunConfig, name: str) -> None:
        self.svc, self.rc, self.name = svc, rc, name
        self.keys = svc.keys
        self.grid = load_grid(rc.grid)
        self.i = self.grid.node_index(name)
        self.p = rc.experiment.protocol
        g, i = self.grid, self.i
        self.n = g.n_dist
        self.neighbours = tuple(g.distributors[j] for j in g.neighbours[i])
        self.views = spaces.views(g).select(np.array([i]))
        self.lines = tuple(int(g.line_ids[li]) for li in self.views.line)
        self.agents = TabularAgents(g.n_states[[i]], g.n_actions[[i]], [i], self.p.seed, [rc.trial],
                                    rc.experiment.learning, self.p.learn_steps)
        self.need_r, self.need_v = needs_neighbours(rc.algorithm)
        self.n_states = int(g.n_states[i])
        self.outages = topology.for_grid(g, rc.experiment.outages)
        self._linked_at: tuple[int | None, set[str]] = (None, set())
        self.alive: dict[str, set[str]] = {}
        self.member_from: dict[str, int] = {}  # neighbour -> first tick it takes part in
        self.obs: dict[int, wire.Obs] = {}
        self.nb: dict[int, dict[str, wire.Neighbour]] = {}
        self.grw: dict[int, float] = {}
        self.started = False
        self.stopped = False
        self.t: int | None = None  # the tick being processed; None until the first observation
        self.updates = 0
        self.partial_ticks = 0
        self.ckpt = Path(rc.checkpoint_dir) / f"node-{name}.ckpt" if rc.checkpoint_dir else None
        self.restored_tick: int | None = None
        self.replay = False  # set when a new plant instance appears mid-run
        if self.ckpt is not None:
            got = checkpoint.guard(self.ckpt, self._ckpt_meta(), shapes={"q": self.agents.q.shape})
            if got is not None:
                self.agents.q[...] = got[0]["q"]
                self.restored_tick = int(got[1]["tick"])
                self.updates = int(got[1].get("updates", 0))

    def _ckpt_meta(self) -> dict:
        return {"role": "node", "id": self.name, "digest": self.rc.digest()}

    def save_checkpoint(self) -> None:
        """Write the table atomically (no-op without a checkpoint directory)."""
        if self.ckpt is not None:
            self.ckpt.parent.mkdir(parents=True, exist_ok=True)
            checkpoint.save(self.ckpt, {"q": self.agents.q},
                            {**self._ckpt_meta(), "tick": -1 if self.t is None else self.t, "updates": self.updates})

    def q_sha256(self) -> str:
        """Digest of this node's table (float32 bytes, state-major)."""
        return hashlib.sha256(self.agents.q.tobytes()).hexdigest()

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

    def _handle(self, item) -> None:
        svc, t = self.svc, self.t
        if item.tag == "alive":
            try:
                role, ident, inst = self.keys.parse_alive(item.key)
            except wire.WireError:
                return
            live = self.alive.setdefault(f"{role}/{ident}", set())
            if role == "plant" and not item.delete and t is not None and inst not in live:
                # A restarted plant goes on from its checkpoint: follow it back to that tick.
                self.replay = True
                self.obs.clear()
            (live.discard if item.delete else live.add)(inst)
            if role == "node" and not live and ident in self.member_from:
                del self.member_from[ident]
                svc.log(t or 0, "neighbour-left", neighbour=ident)
            return
        if item.tag == "ctl":
            m = svc.accept(item, wire.Control, "orchestrator")
            if m is not None:
                self.started = True
                self.stopped = self.stopped or m.cmd == "stop"
            return
        if item.tag == "obs":
            m = svc.accept(item, wire.Obs, "plant")
            if m is None:
                return
            if not all(0 <= x < self.n_states for x in (m.state, m.state if m.act_state is None else m.act_state)):
                svc.bad["bad-state"] += 1
            elif m.tick > self.p.total_steps:
                svc.bad["future"] += 1
            elif t is not None and m.tick < t and not self.replay:
                svc.bad["stale"] += 1
            else:
                # Any newer tick is kept: a node that fell behind (or just joined) catches up to it.
                self.obs[m.tick] = m
            return
        if item.tag == "reward":
            m = svc.accept(item, wire.GlobalReward, "plant")
            if m is not None and self._in_window(m.tick):
                self.grw[m.tick] = m.reward
            return
        if item.tag == "nb":
            m = svc.accept(item, wire.Neighbour, "@key")
            if m is None:
                return
            if m.sender not in self.neighbours:
                svc.bad["unknown-sender"] += 1
                return
            if m.sender not in self.member_from and self.alive.get(f"node/{m.sender}"):
                self.member_from[m.sender] = m.tick
                if self.t is not None and m.tick > 0:
                    svc.log(self.t, "neighbour-joined", neighbour=m.sender, first_tick=m.tick)
            if t is not None and m.tick < t and not 0 < m.tick <= self.p.learn_steps:
                return  # late, but no update ever needed it (tick 0, evaluation)
            if self._in_window(m.tick):
                self.nb.setdefault(m.tick, {})[m.sender] = m

    def _wait(self, ready, timeout: float | None) -> bool:
        """Pump the inbox until ready() or timeout (None: until stopped); returns ready()."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not ready():
            if self.stopped:
                return False
            wait = 0.5 if deadline is None else deadline - time.monotonic()
            if wait <= 0:
                return ready()
            item = self.svc.get(min(wait, 0.5))
            if item is not None:
                self._handle(item)
        return True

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

    def _expected(self, t: int) -> list[str]:
        """Neighbours whose terms for the update at tick t are awaited: linked, live, joined by then."""
        linked = self._linked(t - 1)
        return [j for j in self.neighbours if j in linked and j in self.member_from and self.member_from[j] <= t]

    # ---- the run -------------------------------------------------------------------------------
    def run(self) -> int:
        """Announce, wait for peers, then follow the plant tick by tick; returns an exit code."""
        try:
            return self._run()
        finally:
            self.save_checkpoint()  # also on SIGTERM/SIGINT: nothing learned is lost

    def _run(self) -> int:
        svc, keys = self.svc, self.keys
        svc.subscribe(keys.obs(self.name), "obs")
        if self.need_r or self.need_v:
            for j in self.neighbours:
                svc.subscribe(keys.nb(j), "nb")
        if self.rc.algorithm == "global":
            svc.subscribe(keys.reward, "reward")
        svc.subscribe(keys.ctl, "ctl")
        svc.watch_liveliness(keys.alive_all)
        svc.publisher(keys.req(self.name))
        svc.publisher(keys.nb(self.name))
        svc.announce()
        # Ready once the orchestrator, the plant and every neighbour are seen: their subscriptions,
        # declared before their tokens, are then known here, so nothing published from now is lost.
        needed = ["orchestrator/orchestrator", "plant/plant", *(f"node/{j}" for j in self.neighbours)]
        last = 0.0
        said_ready = False
        while True:
            if self.stopped:
                return 0
            if all(self.alive.get(k) for k in needed):
                if not said_ready and self.restored_tick is not None:
                    svc.log(0, "restore", checkpoint_tick=self.restored_tick, updates=self.updates,
                            q_sha256=self.q_sha256())
                if not said_ready or time.monotonic() - last > HELLO_EVERY_S:
                    svc.log(0, "ready", digest=self.rc.digest(), instance=svc.instance)
                    said_ready, last = True, time.monotonic()
                if self.started or self.obs:
                    break
            item = svc.get(0.05)
            if item is not None:
                self._handle(item)
        # Neighbours present at the start take part from tick 0.
        for j in self.neighbours:
            if self.alive.get(f"node/{j}"):
                self.member_from.setdefault(j, 0)
        if not self._wait(lambda: bool(self.obs), None):
            return 0
        self.t = max(self.obs)  # a late joiner starts at the plant's newest tick
        if self.t > 0:
            svc.log(self.t, "joined")
        s_prev = a_prev = None
        every = self.rc.checkpoint_every
        while True:
            if not self._wait(lambda t=self.t: any(k >= t or self.replay for k in self.obs), None):
                break
            t = max(self.obs)
            if t != self.t:
                # The plant went on without us (we lagged or were held), or a restarted plant went
                # back to its checkpoint: no transition spans the jump.
                svc.log(t, "rewind" if t < self.t else "skipped", ticks=t - self.t)
                s_prev = a_prev = None
                self.t = t
            self.replay = False
            need_grw = self.rc.algorithm == "global" and s_prev is not None and t - 1 < self.p.learn_steps
            if need_grw and not self._wait(lambda t=t: t in self.grw, None):
                break
            o = self.obs.pop(t)
            s = np.array([[o.state]])
            if o.final:
                v = self.agents.values(s)
                a = None
            else:
                s_act = s if o.act_state is None else np.array([[o.act_state]])
                a, v_act = self.agents.act(t, s_act)
                v = v_act if o.act_state is None else self.agents.values(s)
                req = spaces.requests(self.views, a)[0]
                svc.put(keys.req(self.name), wire.Request(keys.run, t, self.name, lines=self.lines,
                                                          requests=tuple(int(x) for x in req)))
            svc.put(keys.nb(self.name), wire.Neighbour(keys.run, t, self.name, value=float(v[0, 0]),
                                                       reward=o.reward))
            if s_prev is not None and t - 1 < self.p.learn_steps and o.reward is not None:
                self._learn(t, o, float(v[0, 0]), s_prev, a_prev)
            self.obs = {k: m for k, m in self.obs.items() if k > t}
            self.nb = {k: m for k, m in self.nb.items() if k > t}
            self.grw = {k: m for k, m in self.grw.items() if k > t}
            if o.final:
                break
            s_prev, a_prev = s_act, a
            self.t = t + 1
            if every and self.t % every == 0:
                self.save_checkpoint()
                # What a restart must get back: a restore event repeats this digest.
                svc.log(self.t, "checkpoint", q_sha256=self.q_sha256())
        svc.log(self.t, "bye", q_sha256=self.q_sha256(), updates=self.updates, partial_ticks=self.partial_ticks,
                bad=dict(svc.bad), cpu_s=cpu_seconds(), main_thread_cpu_s=thread_cpu_seconds())
        return 0

    def _learn(self, t: int, o: wire.Obs, v_own: float, s_prev, a_prev) -> None:
        """Update Q[x_{t-1}, a_{t-1}] once the neighbour terms of tick t are here (or time out)."""
        if self.need_r or self.need_v:
            complete = self._wait(lambda: all(j in self.nb.get(t, {}) for j in self._expected(t)),
                                  self.rc.tick_timeout_s)
            if not complete:
                self.partial_ticks += 1
                self.svc.log(t, "timeout", missing=[j for j in self._expected(t) if j not in self.nb.get(t, {})])
        linked = self._linked(t - 1)
        got = {j: m for j, m in self.nb.get(t, {}).items() if j in linked}
        # F over the linked neighbours that reported for this tick (all of them in a clean run).
        wr, wv = weight_rows(self.rc.algorithm, self.i, [self.grid.node_index(j) for j in got], self.n)
        r_vec = np.zeros((1, self.n))
        v_vec = np.zeros((1, self.n))
        r_vec[0, self.i], v_vec[0, self.i] = o.reward, v_own
        for j, m in got.items():
            k = self.grid.node_index(j)
            r_vec[0, k] = m.reward if m.reward is not None else 0.0
            v_vec[0, k] = m.value
        if self.rc.algorithm == "global":
            reward_term = np.array([[self.grw.pop(t)]])
        else:
            reward_term = weighted_sum(wr[None, None, :], r_vec)
        value_term = weighted_sum(wv[None, None, :], v_vec)
        self.agents.learn(t - 1, s_prev, a_prev, reward_term, value_term)
        self.updates += 1


def main(tc: TransportConfig, rc: RunConfig, name: str) -> int:
    """Run one distributor of a distributed run (`dvf node --id NAME`)."""
    install_signal_handlers()
    try:
        with Service(tc, rc.run_id, "node", name) as svc:
            return run_profiled(Node(svc, rc, name).run, f"node-{name}")
    except Stop:
        return 0
