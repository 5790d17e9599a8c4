"""The plant process: owns the DC simulation, collects requests, arbitrates, solves, publishes."""

from __future__ import annotations

import time

import numpy as np

from dvf import wire
from dvf.config import RunConfig
from dvf.errors import RunError
from dvf.lifecycle import HELLO_EVERY_S, Role, serve
from dvf.membership import Change
from dvf.session import Service
from dvf.steps import Steps
from dvf.ticks import Timeline
from dvf.transport import TransportConfig
from plant import spaces, topology
from plant.grid import load_grid
from plant.sim import PlantSim, warm_kernels

COST_BATCH = 32  # ticks of cost per message to the orchestrator
COST_FLUSH_S = 0.05  # s; flush a partial batch at least this often
RESEND_BATCH = 4096  # ticks of cost per message when resending the history


class CostOutbox:
    """Step costs on their way to the orchestrator: sent in batches, and the whole history again on request."""

    def __init__(self, svc: Service) -> None:
        self.svc, self.keys = svc, svc.keys
        self.history: list[float] = []  # every tick's cost, to resend to a restarted orchestrator
        self.pending: list[float] = []
        self.held: dict[str, list[str]] = {}
        self.t0 = 0  # tick of pending[0]
        self.resend_from: int | None = None  # resend the history from this tick at the next flush
        self.last_flush = time.monotonic()

    def add(self, t: int, cost: float, held: tuple[str, ...]) -> None:
        """Record tick t's cost and the nodes that held it."""
        self.pending.append(cost)
        self.history.append(cost)
        if held:
            self.held[str(t)] = list(held)

    def due(self, waiting_for_grant: bool) -> bool:
        """Whether to flush now: never sit on costs the orchestrator needs to grant more."""
        return bool(self.pending or self.resend_from is not None) and (
            waiting_for_grant or self.resend_from is not None or time.monotonic() - self.last_flush > COST_FLUSH_S)

    def flush(self) -> None:
        """Send what is pending (and a requested resend first)."""
        if self.resend_from is not None:
            done = self.history[: self.t0]
            for lo in range(self.resend_from, len(done), RESEND_BATCH):
                self.svc.put(self.keys.cost, wire.Cost(self.keys.run, lo, "plant",
                                                       costs=tuple(done[lo : lo + RESEND_BATCH]), held={}))
            self.resend_from = None
        if self.pending:
            self.svc.put(self.keys.cost, wire.Cost(self.keys.run, self.t0, "plant", costs=tuple(self.pending),
                                                   held=self.held))
            self.t0 += len(self.pending)
            self.pending, self.held = [], {}
        self.last_flush = time.monotonic()

    def rewind(self, tick: int, history: list[float], resend_from: int | None = 0) -> None:
        """Go back to a checkpoint's tick: its history, and a resend of it (from `resend_from`; None: none)."""
        self.history, self.t0, self.resend_from = history, tick, resend_from
        self.pending, self.held = [], {}


class Plant(Role):
    """The plant's tick loop: one run, batch of one."""

    ROLE = "plant"
    INLINE = True  # each request handled, and the tick it completes solved and published, where it arrives

    def __init__(self, svc: Service, rc: RunConfig) -> None:
        super().__init__(svc, rc, "plant", "plant")
        self.grid = load_grid(rc.grid_file)
        self.timeline = Timeline(rc.experiment.protocol, rc.experiment.learning)
        self.sim = PlantSim(self.grid, rc.experiment.protocol.seed, np.array([rc.trial]), rc.experiment.outages,
                            memo_solve=True, compiled=True)
        # Compiled (or loaded from numba's cache) here, before the token: a tick runs in zenoh's receiving
        # thread (INLINE), and a first compile there of a second or more would stall the session's leases.
        warm_kernels(self.grid)
        self.topology_ticks = set(topology.changes(self.sim.outages))
        lv = self.sim.views
        self.names = self.grid.distributors
        self.index = self.grid.distributor_index
        self.node_views = [np.flatnonzero(lv.owner == i) for i in range(self.grid.n_dist)]
        self.view_lists = [v.tolist() for v in self.node_views]  # each node's views, as _step fills them
        self.obs_keys = [svc.keys.obs(n) for n in self.names]
        self.member_ids = {n: f"node/{n}" for n in self.names}  # as the membership names them
        self.node_lines = [tuple(int(self.grid.line_ids[li]) for li in lv.line[v]) for v in self.node_views]
        self.readings = spaces.Readings(self.grid, lv)
        self.granted = 0
        self.expected: set[str] = set(self.names)
        # Nodes this tick waits for: the expected ones alive when its observations went out (a
        # node seen later missed them, so it joins at the next tick).
        self.tick_expected: set[str] = set()
        self.started = False
        self.costs = CostOutbox(svc)
        self.snap: tuple | None = None
        self.reqs: dict[str, wire.Request] = {}
        # node -> the group whose reqs brought its request this tick: its next observation goes in that
        # group's obss; a node with none (a lone node, one that missed the tick) gets its own obs.
        self.via: dict[str, str] = {}
        self.t = -1  # the tick whose requests are being collected
        self.t0 = 0
        self.stamps = np.zeros(self.timeline.total + 1)
        self.republish: tuple | None = None  # what a rollback puts out again at the go: _publish's arguments

    # ---- inbox ---------------------------------------------------------------------------------
    def _on_member(self, c: Change) -> None:
        if c.role == "orchestrator" and c.new_instance and self.started:
            self.costs.resend_from = 0  # a restarted orchestrator lost what we sent
        if c.role == "node" and c.gone and not self.exact:
            self.tick_expected.discard(c.ident)  # gone: its lines hold from now on

    def _on_ctl(self, m: wire.Control, key: str) -> None:
        if self.on_control(m):
            if m.cmd == "go":
                self.started = True
                self.granted = max(self.granted, m.until)
            return
        if m.cmd == "stop":
            self.stopped = True
        elif m.cmd == "resend":
            self.costs.resend_from = max(0, m.until)
        else:
            self.started = True
            self.granted = max(self.granted, m.until)
            self.expected = {n for n in m.expected if n in self.names}

    def _on_request(self, m: wire.Request, key: str) -> None:
        bad = self.svc.bad
        i = self.index.get(m.sender)
        if i is None:
            bad["unknown-sender"] += 1
        elif m.tick != self.t:
            bad["stale" if m.tick < self.t else "future"] += 1
        elif m.lines != self.node_lines[i]:
            bad["wrong-lines"] += 1
        elif m.sender in self.reqs:
            bad["duplicate"] += 1
        else:
            self.reqs[m.sender] = m

    def _on_requests(self, m: wire.Requests, key: str) -> None:
        for req in m.entries():  # a node group's: each as if that node had sent it
            self._on_request(req, key)
            if self.reqs.get(req.sender) is req:
                self.via[req.sender] = m.sender

    # ---- publishing ----------------------------------------------------------------------------
    def _publish(self, tick: int, s_next: np.ndarray, s_act: np.ndarray | None, r: np.ndarray | None,
                 v_bus: np.ndarray, level: np.ndarray) -> None:
        """Tick `tick`'s observations to every node (and the global reward to global-reward nodes)."""
        if self.ckpt.enabled:  # only a checkpointing plant needs the snapshot
            self._snapshot(tick, s_next, s_act, r, v_bus, level)
        run, final = self.keys.run, self.timeline.is_final(tick)
        live, who = self.svc.members.live, self.member_ids
        self.tick_expected = {n for n in self.expected if live.get(who[n])}
        if r is not None and self.rc.broadcasts_global_reward:
            g = float(spaces.global_reward(r)[0])
            self.svc.put(self.keys.reward, wire.GlobalReward(run, tick, "plant", reward=g))
        own_v, lines = self.readings(v_bus, level)
        states = s_next.tolist()
        acts = None if s_act is None else s_act.tolist()
        rs = None if r is None else r[0].tolist()

        groups: dict[str, list[int]] = {}
        for i, name in enumerate(self.names):
            if (group := self.via.get(name)) is not None:
                groups.setdefault(group, []).append(i)
                continue
            self.svc.put(self.obs_keys[i], wire.make(
                wire.Obs, run, tick, "plant", state=states[i], act_state=None if acts is None else acts[i],
                reward=None if rs is None else rs[i], final=final, v_own_volt=own_v[i], lines=lines(i)))
        for group, idx in groups.items():
            self.svc.put(self.keys.obss(group), wire.Observations(
                run, tick, "plant", nodes=tuple(self.names[i] for i in idx), states=tuple(states[i] for i in idx),
                act_states=None if acts is None else tuple(acts[i] for i in idx),
                rewards=None if rs is None else tuple(rs[i] for i in idx), final=final,
                v_own_volt=tuple(own_v[i] for i in idx), lines=tuple(lines(i) for i in idx)))

    # ---- checkpoints -----------------------------------------------------------------------------
    def _snapshot(self, tick: int, s_next: np.ndarray, s_act: np.ndarray | None, r: np.ndarray | None,
                  v_bus: np.ndarray, level: np.ndarray) -> None:
        """Keep what a restarted plant needs to publish this tick again and carry on from it."""
        self.snap = (tick, {
            "sim_level": self.sim.level.copy(), "sim_v_bus": self.sim.v_bus.copy(),
            "sim_line_state": self.sim.line_state.copy(), "s_next": np.asarray(s_next).copy(),
            "s_act": np.asarray(s_next if s_act is None else s_act).copy(),
            "r": np.zeros((1, self.grid.n_dist)) if r is None else r.copy(),
            "v_bus": v_bus.copy(), "level": level.copy()},
            {"no_act": s_act is None, "no_reward": r is None})

    def save_checkpoint(self) -> None:
        """Write the state at the start of the last published tick (exact recovery keeps only its snapshots)."""
        if self.snap is not None and not self.exact:
            tick, arrays, flags = self._snap_arrays()
            self.ckpt.save(arrays, tick=tick, **flags)

    def _save_snapshot(self) -> None:
        """Snapshot of the tick boundary just published (exact recovery)."""
        if self.snap is None:  # no checkpoint directory: a recovery replays from tick 0
            return
        tick, arrays, flags = self._snap_arrays()
        self.ckpt.save_snapshot(tick, arrays, **flags)
        self.svc.log(tick, "checkpoint")

    def _snap_arrays(self) -> tuple[int, dict[str, np.ndarray], dict]:
        """The last published tick, its arrays with the cost history up to it, and its flags."""
        tick, arrays, flags = self.snap
        return tick, {**arrays, "history": np.array(self.costs.history[:tick], dtype=np.float64)}, flags

    def rollback_to(self, tick: int) -> None:
        """Back to snapshot `tick` (0: the first reset); its observations go out again at the go."""
        self.via = {}  # each node's own obs, until its request of the tick comes again
        if tick == 0:
            self.sim.reset(0)
            self.costs.rewind(0, [], resend_from=self.costs.resend_from)
            self.republish = (0, self.sim.node_states[0], None, None, self.sim.v_bus[0], self.sim.level[0])
        else:
            a, meta = self.ckpt.load_snapshot(tick)
            self.sim.restore(a["sim_level"], a["sim_v_bus"], a["sim_line_state"])
            self.costs.rewind(tick, a["history"].tolist(), resend_from=self.costs.resend_from)
            self.sim.at_tick(tick)
            self.republish = (tick, a["s_next"], None if meta["no_act"] else a["s_act"],
                              None if meta["no_reward"] else a["r"], a["v_bus"], a["level"])
        self.t0 = self.t = tick
        self.svc.log(tick, "restore", checkpoint_tick=tick)

    def peers(self) -> list[str]:
        """The orchestrator and every node."""
        return ["orchestrator/orchestrator", *(f"node/{n}" for n in self.names)]

    def _restore(self) -> int | None:
        """Put the simulation back at its checkpoint and republish that tick; returns the tick or None."""
        got = self.ckpt.load()
        if got is None:
            return None
        a, meta = got
        self.sim.restore(a["sim_level"], a["sim_v_bus"], a["sim_line_state"])
        tick = int(meta["tick"])
        self.costs.rewind(tick, a["history"].tolist())  # the orchestrator takes the replayed costs
        self.sim.at_tick(tick)
        self._publish(tick, a["s_next"], None if meta["no_act"] else a["s_act"],
                      None if meta["no_reward"] else a["r"], a["v_bus"], a["level"])
        self.svc.log(tick, "restore", checkpoint_tick=tick)
        return tick

    # ---- the run -------------------------------------------------------------------------------
    def start(self) -> Steps:
        """Start when the orchestrator says so and every expected node's token is seen here.

        A node's subscriptions, declared before its token, are then known to this session too.
        """
        svc, keys = self.svc, self.keys
        svc.route(keys.req("*"), wire.Request, "@key", self._on_request)
        svc.route(keys.reqs("*"), wire.Requests, "@key", self._on_requests)
        svc.route(keys.ctl, wire.Control, "orchestrator", self._on_ctl)
        svc.watch_members(self._on_member)
        for name in self.names:
            svc.publisher(keys.obs(name))
        svc.announce()
        deadline, last_hello = time.monotonic() + self.rc.give_up_s, 0.0
        # With exact recovery the run starts by the orchestrator's first recovery: this loop ends by its hold.
        while self.duplicate() or self.exact or not (
                self.started and svc.members.all_alive(f"node/{n}" for n in self.expected)):
            if self.stopped or time.monotonic() > deadline:
                return False
            if time.monotonic() - last_hello > HELLO_EVERY_S and not self.duplicate():
                self.hello(0, "ready")
                last_hello = time.monotonic()
            yield 0.05
        t0 = self._restore()
        if t0 is None:
            t0 = 0
            self.sim.reset(0)
            self._publish(0, self.sim.node_states[0], None, None, self.sim.v_bus[0], self.sim.level[0])
        self.t0 = t0
        self.stamps[t0] = time.perf_counter()
        return True

    def _collect(self, t: int) -> Steps:
        """Gather tick t's requests until all expected are in (or the tick timeout passes) and it is granted."""
        self.t, self.reqs, self.via = t, {}, {}
        deadline = time.monotonic() + self.rc.tick_timeout_s
        if self.exact:  # every node's request, however long it takes: a node that is gone is recovered
            deadline = time.monotonic() + self.rc.give_up_s
            self.tick_expected = set(self.names)
        while not self.stopped:
            granted = self.granted > t
            if granted and self.tick_expected <= self.reqs.keys():
                return True
            if self.exact and time.monotonic() > deadline:
                missing = ", ".join(sorted(n for n in self.names if n not in self.reqs))
                raise RunError(f"plant: no request of tick {t} from {missing} for {self.rc.give_up_s:g} s; "
                               f"restart it with its argv from pids.json")
            if self.costs.due(not granted):
                self.costs.flush()
            wait = deadline - time.monotonic()
            if wait <= 0 and granted and not self.exact:
                return True  # missing requesters hold this tick
            yield min(max(wait, 0.0), 0.5) if granted else 0.5
        return False

    def _step(self, t: int) -> None:
        """Apply tick t's requests, solve, log its cost, reset the episode if it ends, publish tick t + 1."""
        req = [0] * self.sim.views.owner.size  # a missing node's lines hold
        for name, m in self.reqs.items():
            for v, r in zip(self.view_lists[self.index[name]], m.requests, strict=True):
                req[v] = r
        if t in self.topology_ticks:
            mask = topology.in_service(self.grid, self.sim.outages, t)
            self.svc.log(t, "topology", open_lines=[self.grid.line_ids[k] for k in np.flatnonzero(mask == 0)])
        self.sim.apply(np.array([req], dtype=np.int64), t)
        r = self.sim.rewards
        self.costs.add(t, float(self.sim.cost[0]), tuple(sorted(set(self.names) - set(self.reqs))))
        s_next, v_bus, level = self.sim.node_states[0], self.sim.v_bus[0], self.sim.level[0]
        s_act = None
        if self.timeline.resets_after(t):
            self.sim.reset(t + 1)
            s_act = self.sim.node_states[0]
        self._publish(t + 1, s_next, s_act, r, v_bus, level)
        self.stamps[t + 1] = time.perf_counter()
        # After the observations: the last cost ends the run (the orchestrator's stop), and a node that
        # heard the stop before its last observation would miss the last update.
        if len(self.costs.pending) >= COST_BATCH or self.timeline.is_final(t + 1):
            self.costs.flush()

    def ticks(self) -> Steps:
        """Every tick from the start (or the checkpoint) to the end of the run."""
        every = self.rc.checkpoint_every
        if self.republish is not None:  # the go of a recovery: the snapshot's tick goes out again
            args, self.republish = self.republish, None
            self._publish(*args)
            self.stamps[args[0]] = time.perf_counter()
        for t in range(self.t0, self.timeline.total):
            if not (yield from self._collect(t)):
                return
            self._step(t)
            self.t = t + 1
            if every and (t + 1) % every == 0:
                if self.exact:
                    self._save_snapshot()
                else:
                    self.save_checkpoint()

    def stop(self) -> int:
        """Bye, with the tick-time percentiles, the bad messages and the CPU used."""
        dt_us = np.diff(self.stamps[self.t0 : max(self.t, self.t0) + 1]) * 1e6
        dt_us = dt_us if dt_us.size else np.zeros(1)
        tick_us = {"p50": round(float(np.median(dt_us)), 1), "p99": round(float(np.percentile(dt_us, 99)), 1),
                   "mean": round(float(dt_us.mean()), 1)}
        self.svc.log(max(self.t, 0), "bye", bad=dict(self.svc.bad), tick_us=tick_us, **self.usage())
        return 0


def main(tc: TransportConfig, rc: RunConfig) -> int:
    """Run the plant of one distributed run (`dvf plant`); inline, it sends from zenoh's receiving thread too."""
    return serve(lambda svc: Plant(svc, rc), tc, rc, "plant", "plant", "plant", inline=Plant.runs_inline())
