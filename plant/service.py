"""The plant process: owns the DC simulation, collects requests, arbitrates, solves, publishes."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from dvf import checkpoint, wire
from dvf.service import Service, Stop, cpu_seconds, install_signal_handlers, run_profiled, thread_cpu_seconds
from dvf.transport import TransportConfig
from node_agent.qlearning import weighted_sum
from orchestrator.config import RunConfig
from plant import spaces, topology
from plant.grid import load_grid
from plant.sim import PlantSim

HELLO_EVERY_S = 0.5
COST_BATCH = 32  # ticks of cost per message to the orchestrator
COST_FLUSH_S = 0.05  # s; flush a partial batch at least this often
RESEND_BATCH = 4096  # ticks of cost per message when resending the history


class Plant:
    """The plant's tick loop over a Service; one run, batch of one."""

    def __init__(self, svc: Service, rc: RunConfig) -> None:
        self.svc, self.rc = svc, rc
        self.keys = svc.keys
        self.grid = load_grid(rc.grid)
        self.p = rc.experiment.protocol
        self.sim = PlantSim(self.grid, self.p.seed, np.array([rc.trial]), rc.experiment.outages, memo_solve=True)
        self.topology_ticks = set(topology.changes(self.sim.outages))
        vw = self.sim.views
        self.names = self.grid.distributors
        self.node_views = [np.flatnonzero(vw.owner == i) for i in range(self.grid.n_dist)]
        self.node_lines = [tuple(self.grid.line_ids[li] for li in vw.line[v]) for v in self.node_views]
        self.ones = np.ones((1, 1, self.grid.n_dist))
        self.view_line_ids = [int(self.grid.line_ids[li]) for li in vw.line]
        self.view_bounds = [*vw.starts.tolist(), int(vw.owner.size)]
        self.granted = 0
        self.expected: set[str] = set(self.names)
        # Nodes this tick waits for: the expected ones alive when its observations went out (a
        # node seen later missed them, so it joins at the next tick).
        self.tick_expected: set[str] = set()
        self.alive: dict[str, set[str]] = {}  # node -> live instances
        self.started = False
        self.stopped = False
        self._costs: list[float] = []
        self._held: dict[str, list[str]] = {}
        self._cost_t0 = 0
        self._last_flush = time.monotonic()
        self.ckpt = Path(rc.checkpoint_dir) / "plant.ckpt" if rc.checkpoint_dir else None
        self.snap: tuple | None = None
        self.history: list[float] = []  # every tick's cost, to resend to a restarted orchestrator
        self.orchestrators: set[str] = set()
        self._resend = False
        self._resend_from = 0

    def _flush_costs(self) -> None:
        if self._resend:
            self._resend = False
            done = self.history[: self._cost_t0]
            for lo in range(self._resend_from, len(done), RESEND_BATCH):
                self.svc.put(self.keys.cost, wire.Cost(self.keys.run, lo, "plant",
                                                       costs=tuple(done[lo : lo + RESEND_BATCH]), held={}))
        if self._costs:
            self.svc.put(self.keys.cost, wire.Cost(self.keys.run, self._cost_t0, "plant",
                                                   costs=tuple(self._costs), held=self._held))
            self._cost_t0 += len(self._costs)
            self._costs, self._held = [], {}
        self._last_flush = time.monotonic()

    # ---- inbox handling ------------------------------------------------------------------------
    def _handle(self, item, t: int, reqs: dict[str, wire.Request]) -> None:
        if item.tag == "alive":
            try:
                role, ident, inst = self.keys.parse_alive(item.key)
            except wire.WireError:
                return
            if role == "orchestrator" and not item.delete:
                if self.started and inst not in self.orchestrators:
                    self._resend, self._resend_from = True, 0  # a restarted orchestrator lost what we sent
                self.orchestrators.add(inst)
            if role == "node":
                live = self.alive.setdefault(ident, set())
                (live.discard if item.delete else live.add)(inst)
                if not live:
                    self.tick_expected.discard(ident)  # gone: its lines hold from now on
            return
        if item.tag == "ctl":
            m = self.svc.accept(item, wire.Control, "orchestrator")
            if m is None:
                return
            if m.cmd == "stop":
                self.stopped = True
            elif m.cmd == "resend":
                self._resend, self._resend_from = True, max(0, m.until)
            else:
                self.started = True
                self.granted = max(self.granted, m.until)
                self.expected = {n for n in m.expected if n in self.names}
            return
        if item.tag == "req":
            m = self.svc.accept(item, wire.Request, "@key")
            if m is None:
                return
            if m.sender not in self.names:
                self.svc.bad["unknown-sender"] += 1
            elif m.tick != t:
                self.svc.bad["stale" if m.tick < t else "future"] += 1
            elif m.lines != self.node_lines[self.names.index(m.sender)]:
                self.svc.bad["wrong-lines"] += 1
            elif m.sender in reqs:
                self.svc.bad["duplicate"] += 1
            else:
                reqs[m.sender] = m

    # ---- publishing ----------------------------------------------------------------------------
    # ---- checkpoints -----------------------------------------------------------------------------
    def _ckpt_meta(self) -> dict:
        return {"role": "plant", "id": "plant", "digest": self.rc.digest()}

    def save_checkpoint(self) -> None:
        """Write the state at the start of the last published tick (no-op without a directory)."""
        if self.ckpt is None or self.snap is None:
            return
        tick, arrays, flags = self.snap
        self.ckpt.parent.mkdir(parents=True, exist_ok=True)
        history = np.array(self.history[:tick], dtype=np.float64)
        checkpoint.save(self.ckpt, {**arrays, "history": history}, {**self._ckpt_meta(), "tick": tick, **flags})

    def _restore(self) -> int | None:
        """Put the simulation back at its checkpoint and republish that tick; returns the tick or None."""
        if self.ckpt is None:
            return None
        got = checkpoint.guard(self.ckpt, self._ckpt_meta())
        if got is None:
            return None
        a, meta = got
        self.sim.level, self.sim.v_bus, self.sim.line_state = a["sim_level"], a["sim_v_bus"], a["sim_line_state"]
        tick = int(meta["tick"])
        self._cost_t0 = tick  # the orchestrator takes the replayed costs over the ones it had
        self.history = a["history"].tolist()
        self._resend, self._resend_from = True, 0  # whoever orchestrates now gets every cost up to here
        self.sim.at_tick(tick)
        self._publish_obs(tick, a["s_next"], None if meta["no_act"] else a["s_act"],
                          None if meta["no_reward"] else a["r"], bool(meta["final"]), a["v_bus"], a["level"])
        self.svc.log(tick, "restore", checkpoint_tick=tick)
        return tick

    def _snapshot(self, tick: int, s_next: np.ndarray, s_act: np.ndarray | None, r: np.ndarray | None,
                  final: bool, v_bus: np.ndarray, level: np.ndarray) -> None:
        """Keep what a restarted plant needs to publish this tick again and carry on from it."""
        self.snap = (tick, {
            "sim_level": self.sim.level.copy(), "sim_v_bus": self.sim.v_bus.copy(),
            "sim_line_state": self.sim.line_state.copy(), "s_next": np.asarray(s_next).copy(),
            "s_act": np.asarray(s_next if s_act is None else s_act).copy(),
            "r": np.zeros((1, self.grid.n_dist)) if r is None else r.copy(),
            "v_bus": v_bus.copy(), "level": level.copy()},
            {"no_act": s_act is None, "no_reward": r is None, "final": bool(final)})

    def _publish_obs(self, tick: int, s_next: np.ndarray, s_act: np.ndarray | None, r: np.ndarray | None,
                     final: bool, v_bus: np.ndarray, level: np.ndarray) -> None:
        if self.ckpt is not None:  # only a checkpointing plant needs the snapshot
            self._snapshot(tick, s_next, s_act, r, final, v_bus, level)
        vw = self.sim.views
        run = self.keys.run
        self.tick_expected = {n for n in self.expected if self.alive.get(n)}
        if r is not None and self.rc.algorithm == "global":
            g = float(weighted_sum(self.ones, r)[0, 0])
            self.svc.put(self.keys.reward, wire.GlobalReward(run, tick, "plant", reward=g))
        other_v = v_bus[vw.other_bus].tolist()
        lv = level[vw.line].tolist()
        ids, bounds = self.view_line_ids, self.view_bounds
        states, own_v = s_next.tolist(), v_bus.tolist()
        acts = None if s_act is None else s_act.tolist()
        rs = None if r is None else r[0].tolist()
        for i, name in enumerate(self.names):
            lo, hi = bounds[i], bounds[i + 1]
            self.svc.put(self.keys.obs(name), wire.Obs(
                run, tick, "plant", state=states[i], act_state=None if acts is None else acts[i],
                reward=None if rs is None else rs[i], final=final, v_own_volt=own_v[i],
                lines=tuple(zip(ids[lo:hi], other_v[lo:hi], lv[lo:hi], strict=True))))

    def _hello(self, tick: int, event: str) -> None:
        self.svc.log(tick, event, digest=self.rc.digest(), instance=self.svc.instance)

    # ---- the run -------------------------------------------------------------------------------
    def run(self) -> int:
        """Wait for start, then tick until the end; returns an exit code."""
        try:
            return self._run()
        finally:
            self.save_checkpoint()  # also on SIGTERM/SIGINT

    def _run(self) -> int:
        svc, keys, total = self.svc, self.keys, self.p.total_steps
        svc.subscribe(keys.req("*"), "req")
        svc.subscribe(keys.ctl, "ctl")
        svc.watch_liveliness(keys.alive_all)
        for name in self.names:
            svc.publisher(keys.obs(name))
        svc.announce()
        last_hello = 0.0
        dummy: dict = {}
        # Start when the orchestrator says so and every expected node's token is seen here (its
        # subscriptions, declared before its token, are then known to this session too).
        while not (self.started and all(self.alive.get(n) for n in self.expected)):
            if self.stopped:
                return 0
            if time.monotonic() - last_hello > HELLO_EVERY_S:
                self._hello(0, "ready")
                last_hello = time.monotonic()
            item = svc.get(0.05)
            if item is not None:
                self._handle(item, -1, dummy)
        t0 = self._restore()
        if t0 is None:
            t0 = 0
            self.sim.reset(0)
            self._publish_obs(0, self.sim.node_states[0], None, None, total == 0, self.sim.v_bus[0],
                              self.sim.level[0])
        every = self.rc.checkpoint_every
        stamps = np.zeros(total + 1)
        stamps[t0] = time.perf_counter()
        t = t0
        for t in range(t0, total):
            reqs: dict[str, wire.Request] = {}
            deadline = time.monotonic() + self.rc.tick_timeout_s
            while not self.stopped:
                if self.granted > t and all(n in reqs for n in self.tick_expected):
                    break
                if (self._costs or self._resend) and (self.granted <= t or self._resend
                                                      or time.monotonic() - self._last_flush > COST_FLUSH_S):
                    self._flush_costs()  # never sit on costs the orchestrator needs to grant more
                wait = deadline - time.monotonic()
                if wait <= 0 and self.granted > t:
                    break  # missing requesters hold this tick
                item = svc.get(wait if self.granted > t else 0.5)
                if item is not None:
                    self._handle(item, t, reqs)
            if self.stopped:
                break
            req = np.zeros((1, self.sim.views.owner.size), dtype=np.int64)
            for name, m in reqs.items():
                req[0, self.node_views[self.names.index(name)]] = m.requests
            held = tuple(sorted(set(self.names) - set(reqs)))
            if t in self.topology_ticks:
                mask = topology.in_service(self.grid, self.sim.outages, t)
                svc.log(t, "topology", open_lines=[self.grid.line_ids[k] for k in np.flatnonzero(mask == 0)])
            self.sim.apply(req, t)
            r = self.sim.rewards
            self._costs.append(float(spaces.step_cost(r)[0]))
            self.history.append(self._costs[-1])
            if held:
                self._held[str(t)] = list(held)
            if len(self._costs) >= COST_BATCH or t + 1 == total:
                self._flush_costs()
            s_next, v_bus, level = self.sim.node_states[0], self.sim.v_bus[0], self.sim.level[0]
            s_act = None
            if (t + 1) % self.p.episode_steps == 0 and t + 1 < total:
                self.sim.reset(t + 1)
                s_act = self.sim.node_states[0]
            self._publish_obs(t + 1, s_next, s_act, r, t + 1 == total, v_bus, level)
            stamps[t + 1] = time.perf_counter()
            if every and (t + 1) % every == 0:
                self.save_checkpoint()
        dt_us = np.diff(stamps[t0 : t + 2]) * 1e6 if total > t0 else np.zeros(1)
        tick_us = {"p50": round(float(np.median(dt_us)), 1), "p99": round(float(np.percentile(dt_us, 99)), 1),
                   "mean": round(float(dt_us.mean()), 1)}
        svc.log(total, "bye", bad=dict(svc.bad), cpu_s=cpu_seconds(), main_thread_cpu_s=thread_cpu_seconds(),
                tick_us=tick_us)
        return 0


def main(tc: TransportConfig, rc: RunConfig) -> int:
    """Run the plant of one distributed run (`dvf plant`)."""
    install_signal_handlers()
    try:
        with Service(tc, rc.run_id, "plant", "plant") as svc:
            return run_profiled(Plant(svc, rc).run, "plant")
    except Stop:
        return 0
