"""The orchestrator process: admits processes, grants ticks, runs the phases, logs, writes the summary."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from dvf import wire
from dvf.config import ALGORITHMS, RunConfig
from dvf.errors import RunError
from dvf.lifecycle import BYE_AGAIN_S, DUPLICATE_GRACE_S, Role, serve
from dvf.membership import Change
from dvf.results import Departures, record, write_summary
from dvf.session import Service
from dvf.ticks import Timeline
from dvf.transport import TransportConfig
from dvf.usage import cpu_seconds
from plant.grid import load_grid

WINDOW = 256  # ticks the plant may run ahead of the last cost the orchestrator has logged
BYE_TIMEOUT_S = 5.0  # s for the byes of a small grid; each process adds BYE_PER_PROCESS_S (a big grid's end is busy)
BYE_PER_PROCESS_S = 0.2
BYE_GONE_S = 2.0  # s the byes of processes whose tokens are gone are still waited for (in flight)
RESEND_AFTER_S = 3.0  # s without progress before asking the plant to resend costs


class OrchestratorError(RunError):
    """A run that cannot go on; the message names the cause and the fix."""


class EventLog:
    """events.jsonl: one JSON object per line, flushed as written."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = path.open("a", buffering=1)

    def write(self, event: str, **data) -> None:
        """Append one event with a wall-clock timestamp."""
        self.f.write(json.dumps({"time": round(time.time(), 6), "event": event, **data}) + "\n")

    def close(self) -> None:
        """Close the file."""
        self.f.close()


class Orchestrator(Role):
    """Admits the plant and every node, then paces the plant and records each tick's cost."""

    ROLE = "orchestrator"

    def __init__(self, svc: Service, rc: RunConfig, out_dir: Path, progress: bool) -> None:
        super().__init__(svc, rc, "orchestrator", "orchestrator")
        self.out = out_dir
        self.grid = load_grid(rc.grid_file)
        self.timeline = Timeline(rc.experiment.protocol, rc.experiment.learning)
        self.names = self.grid.distributors
        self.need = {"plant/plant", *(f"node/{n}" for n in self.names)}
        self.events = EventLog(out_dir / "events.jsonl")
        self.progress = progress
        self.ready: dict[str, str] = {}  # "role/id" -> instance
        self.byes: dict[str, dict] = {}
        self.waiting: dict[str, list[str]] = {}  # "role/id" -> the peers it last said it waits to see
        self._saved_last = False  # the checkpoint of the finished run is written
        self.plant_bye_tick: int | None = None  # the tick the plant had reached when it said bye
        self.granted = 0
        self.costs = np.full(self.timeline.total, np.nan)
        self.taking_costs = False  # costs count from the start of the ticks to the stop
        self.held: list[tuple[int, list[str]]] = []
        self.departures = Departures()  # what may make the result differ from a clean run's
        self.done = 0  # ticks whose cost is in, from tick 0 without a gap
        self.wall_s = 0.0
        # Exact recovery: the epoch of the last one (ms of the clock, so that a restarted orchestrator's is
        # newer), the snapshots each process reported holding, those that rolled back, and whether one is due.
        self.epoch = 0
        self.holding: dict[str, list[int]] = {}
        self.rolled: set[str] = set()
        self.recovery_due = False
        self.agent_faults: dict[str, str] = {}  # node -> the line its agent's fault gave (--agent)
        self.user_agents = {d for d in self.names if rc.agents and rc.agent_of(d) not in ALGORITHMS}
        self.agent_stop: str | None = None  # the first fault of a run started with --on-agent-fault stop

    # ---- checkpoints -----------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        """Write the costs gathered so far and the grant (nothing before the ticks start, nothing new after the end)."""
        if (self.taking_costs or self.done) and not self._saved_last:
            self.ckpt.save({"costs": self.costs}, granted=self.granted)

    def _restore(self) -> bool:
        """Costs and grant of a run this orchestrator already started; whether there was one."""
        got = self.ckpt.load(shapes={"costs": self.costs.shape})
        if got is None:
            return False
        self.costs[...] = got[0]["costs"]
        self.granted = int(got[1]["granted"])
        self.events.write("restore", who="orchestrator/orchestrator", granted=self.granted,
                          ticks=int(np.count_nonzero(~np.isnan(self.costs))))
        return True

    # ---- inbox ---------------------------------------------------------------------------------
    def _ctl(self, cmd: str, until: int, epoch: int = 0, expected: tuple[str, ...] | None = None) -> None:
        """Publish a control; `expected` is the nodes to wait for, or for a stop the processes owing a bye."""
        self.svc.put(self.keys.ctl, wire.Control(self.keys.run, epoch, "orchestrator", cmd=cmd, until=until,
                                                 expected=self.names if expected is None else expected))

    def _on_member(self, c: Change) -> None:
        self.events.write("join" if c.joined else "leave", role=c.role, id=c.ident, instance=c.instance)
        if c.joined and len(self.svc.members.live.get(c.who, ())) > 1:
            self.events.write("duplicate", who=c.who, instances=sorted(self.svc.members.live[c.who]))
        if self.exact and self.taking_costs and c.joined and not c.new_instance and c.who in self.need:
            # The same instance back after its lease ran out (a partition): Zenoh dropped what was queued on
            # the links it closed and never sends it again, so every process replays from a common snapshot,
            # as after a restart.
            self.recovery_due = True

    def _on_log(self, m: wire.Log, key: str) -> None:
        who = "/".join(key.split("/")[-2:])
        if m.event == "ready":
            self._on_ready(who, m.data)
            return
        if m.event in ("holding", "rolled-back"):
            self._on_recovery_reply(who, m)
        if m.event == "waiting":
            peers = m.data.get("missing")
            self.waiting[who] = [str(w)[:64] for w in peers[:8]] if isinstance(peers, list) else []
        self._departure(who, m)
        node = who.removeprefix("node/")
        # Only a node this run gave a user's agent can fault, and only a stop-on-fault run stops for it: a
        # forged event on another key, or in another run, changes nothing.
        if m.event == "agent-fault" and who in self.need and node in self.user_agents:
            line = str(m.data.get("line", "an agent fault"))[:500]
            self.agent_faults.setdefault(node, line)
            if self.rc.on_agent_fault == "stop" and self.agent_stop is None:
                self.agent_stop = line
        if m.event == "bye":
            self.byes[who] = m.data
            if who == "plant/plant":  # the highest: a forged early bye cannot undo the real one
                self.plant_bye_tick = max(m.tick, self.plant_bye_tick or 0)
        # A sender's data never overrides the record's own fields.
        self.events.write(m.event, who=who, tick=m.tick,
                          **{k: v for k, v in m.data.items() if k not in ("time", "event", "who", "tick")})

    def _departure(self, who: str, m: wire.Log) -> None:
        """Note a node that went on without a neighbour, or a process that rejoined from its checkpoint."""
        node, neighbour = who.removeprefix("node/"), m.data.get("neighbour")
        if m.event == "neighbour-left" and who.startswith("node/") and neighbour in self.names:
            self.departures.left(node, neighbour, m.tick)
        elif m.event == "neighbour-joined" and who.startswith("node/") and neighbour in self.names:
            first = m.data.get("first_tick")
            self.departures.joined(node, neighbour, first if isinstance(first, int) else m.tick)
        elif m.event == "restore" and self.taking_costs and not self.exact and who in self.need:
            self.departures.restored(who, m.tick)

    def _on_ready(self, who: str, data: dict) -> None:
        digest = data.get("digest")
        if digest != self.rc.digest:
            if self.granted:
                # A run that is going is not ended by someone else's process (or a forged message).
                self.svc.bad["other-digest"] += 1
                self.events.write("refused", who=who, reason="ready with another configuration's digest",
                                  digest=str(digest)[:64])
                return
            raise OrchestratorError(
                f"{who} runs a different configuration (digest {digest}, mine {self.rc.digest}); "
                f"start every process with the same --grid, --algorithm, --seed, --trial, steps and --run-id")
        inst = str(data.get("instance"))
        if self.ready.get(who) != inst:
            self.events.write("ready", who=who, instance=inst)
            if self.exact and self.taking_costs and who in self.need:
                self.recovery_due = True  # a process came back: every process rolls back to a common snapshot
            if who == "plant/plant" and self.granted:
                self._ctl("grant", self.granted)  # a restarted plant needs its grant again
        self.ready[who] = inst

    def _on_cost(self, m: wire.Cost, key: str) -> None:
        if not self.taking_costs or m.tick + len(m.costs) > self.costs.size:
            return
        self.costs[m.tick : m.tick + len(m.costs)] = m.costs
        for k, c in enumerate(m.costs):
            t = m.tick + k
            who = m.held.get(str(t))
            self.events.write("cost", tick=t, cost=c, **({"held": who} if who else {}))
            if who:
                self.held.append((t, who))

    # ---- exact recovery --------------------------------------------------------------------------
    def _on_recovery_reply(self, who: str, m: wire.Log) -> None:
        """A process's answer to a hold (its snapshots) or to a rollback; repeats get the command again."""
        if who not in self.need or m.data.get("epoch") != self.epoch or not self.epoch:
            return
        if m.event == "holding":
            snaps = m.data.get("snapshots")
            every, total = self.rc.checkpoint_every, self.timeline.total
            if not (isinstance(snaps, list) and len(snaps) <= 16 and all(
                    isinstance(t, int) and not isinstance(t, bool) and 0 < t <= total and every and t % every == 0
                    for t in snaps)):
                self.svc.bad["bad-snapshots"] += 1
                return
            self.holding[who] = snaps
        else:
            self.rolled.add(who)

    def _recover(self) -> None:
        """Exact recovery: hold every process, roll all back to the newest snapshot all hold, let them go.

        Starts over with a new epoch whenever another process comes back meanwhile.
        """
        while True:
            self.recovery_due = False
            self.epoch = e = max(self.epoch + 1, time.time_ns() // 1_000_000)
            self.holding, self.rolled = {}, set()
            self.events.write("hold", epoch=e)
            if not self._until(lambda: self.need - set(self.holding), lambda e=e: self._ctl("hold", 0, e),
                               "said which snapshots it holds"):
                continue
            tick = max(set.intersection(*(set(self.holding[w]) for w in self.need)), default=0)
            self.costs[tick:] = np.nan
            self.done = min(self.done, tick)
            self.held = [(t, who) for t, who in self.held if t < tick]
            if not self._until(lambda: self.need - self.rolled, lambda e=e, t=tick: self._ctl("rollback", t, e),
                               "rolled back"):
                continue
            self.granted = max(min(self.timeline.total, tick + WINDOW), self.granted)
            self._ctl("go", self.granted, e)
            self.events.write("rollback", epoch=e, tick=tick, snapshots={w: self.holding[w] for w in sorted(self.need)})
            return

    def _until(self, missing, send, what: str) -> bool:
        """send() every second until missing() is empty (True) or another recovery is due (False).

        OrchestratorError naming the processes still missing after the start timeout.
        """
        deadline = time.monotonic() + self.rc.start_timeout_s
        while missing():
            if self.recovery_due:
                return False
            if time.monotonic() > deadline:
                raise OrchestratorError(f"recovery {self.epoch}: {', '.join(sorted(missing()))} never {what} within "
                                        f"{self.rc.start_timeout_s:g} s; start it again with its argv from pids.json")
            send()
            self.wait(lambda: not missing() or self.recovery_due, 1.0)
        return True

    # ---- the run -------------------------------------------------------------------------------
    def start(self) -> bool:
        """Admit every process (or carry on from the checkpoint), then start or re-grant the plant."""
        svc, keys, p = self.svc, self.keys, self.rc.experiment.protocol
        svc.route(keys.cost, wire.Cost, "plant", self._on_cost)
        svc.route(keys.log_all, wire.Log, "@key", self._on_log)
        svc.watch_members(self._on_member)
        svc.publisher(keys.ctl)
        svc.announce()
        self.events.write("run", run=keys.run, grid=self.grid.name, algorithm=self.rc.algorithm,
                          trial=self.rc.trial, seed=p.seed, learn_steps=p.learn_steps,
                          eval_steps=p.eval_steps, digest=self.rc.digest,
                          **({"agents": [list(x) for x in self.rc.agents], "on_agent_fault": self.rc.on_agent_fault}
                             if self.rc.agents else {}))
        restored = self._restore()
        if restored and not self.wait(lambda: not self.duplicate(), DUPLICATE_GRACE_S + 1.0):
            return False
        if not restored and not self.wait(lambda: not self.duplicate() and self.need <= set(self.ready),
                                          self.rc.start_timeout_s):
            unseen, linked = self._not_ready()
            self.events.write("start-timeout", unseen=unseen, linked=linked)
            raise OrchestratorError(f"still waiting for {self._missing()} after {self.rc.start_timeout_s:g} s; "
                                    f"start them with the same --run-id {keys.run} and --connect to this process")
        self.taking_costs = True
        if self.exact:
            self._recover()  # the start, from tick 0 or from the snapshots of a resumed run
            if not restored:
                self.events.write("phase", phase=self.timeline.phase(0), tick=0)
        elif restored:
            self._ctl("grant", self.granted)  # carry on: the plant and nodes already run (or restore too)
        else:
            self.granted = min(self.timeline.total, WINDOW)
            self._ctl("start", self.granted)
            self.events.write("phase", phase=self.timeline.phase(0), tick=0)
        return True

    def _not_ready(self) -> tuple[list[str], dict[str, list[str]]]:
        """Who has not said ready: those whose token is not seen here, and the linked ones with what they wait for."""
        missing = sorted(self.need - set(self.ready))
        unseen = [w for w in missing if not self.svc.members.alive(w)]
        return unseen, {w: self.waiting.get(w, []) for w in missing if w not in unseen}

    def _missing(self) -> str:
        """Who has not said ready, and how far each got: linked (its token is seen here) or not."""
        unseen, linked = self._not_ready()
        parts = []
        if unseen:
            parts.append(f"{', '.join(unseen[:12])}{' ...' if len(unseen) > 12 else ''} ({len(unseen)}: no token seen: "
                         f"not started, still starting, or not linked to this process)")
        if linked:
            waits = [f"{w} (waits for {', '.join(p)})" if p else w for w, p in list(linked.items())[:12]]
            parts.append(f"{', '.join(waits)}{' ...' if len(linked) > 12 else ''} ({len(linked)}: linked, not "
                         f"ready: waiting for their own peers, or running another configuration)")
        return "; ".join(parts)

    def _advance(self, bar) -> bool:
        """Take in the costs that arrived: grant more, log the phase, checkpoint; whether any tick completed."""
        total, learn = self.timeline.total, self.rc.experiment.protocol.learn_steps
        new_done = self.done
        while new_done < total and not np.isnan(self.costs[new_done]):
            new_done += 1
        if new_done == self.done:
            return False
        if self.done < learn <= new_done:
            self.events.write("phase", phase="eval", tick=learn)
        bar.update(new_done - self.done)
        prev, self.done = self.done, new_done
        if self.granted < total and self.granted - self.done < WINDOW // 2:
            self.granted = min(total, self.done + WINDOW)
            self._ctl("grant", self.granted)
        every = self.rc.checkpoint_every
        if every and self.done // every > prev // every:
            self.save_checkpoint()
        return True

    def ticks(self) -> None:
        """Pace the plant until every tick's cost is in; ask for lost costs, give up on a run that stalls."""
        total, svc = self.timeline.total, self.svc
        bar = _bar(total, self.progress, f"{self.grid.name}/{self.rc.label}")
        t0 = time.perf_counter()
        last_progress = last_resend = time.monotonic()
        while self.done < total:
            svc.pump(0.5)
            if self.agent_stop is not None:
                raise OrchestratorError(self.agent_stop)
            if self.recovery_due:
                self._recover()
                last_progress = time.monotonic()
            if self._advance(bar):
                last_progress = time.monotonic()
                continue
            plant_alive = svc.members.alive("plant/plant")
            if self.plant_bye_tick is not None and self.plant_bye_tick < total and not plant_alive:
                raise OrchestratorError(f"the plant stopped at tick {self.plant_bye_tick} of {total}, before the end: "
                                        f"it got a stop that this orchestrator did not send (see events.jsonl); "
                                        f"restrict who may publish on {self.keys.ctl} (dvf acl)")
            now = time.monotonic()
            if now - max(last_progress, last_resend) > RESEND_AFTER_S and plant_alive:
                last_resend = now
                self._ctl("resend", self.done)
                # And the grant again: one sent while the plant's link was down (its lease ran out and the same
                # instance came back) is lost, and the plant would wait for it until the run gives up.
                if self.granted:
                    self._ctl("grant", self.granted)
                self.events.write("resend", tick=self.done)
            if now - last_progress > self.rc.stall_s:
                if not plant_alive:
                    if now - last_progress < self.rc.start_timeout_s:
                        continue  # the plant is gone: give it until the start timeout to come back
                    raise OrchestratorError(
                        f"the plant left at tick {self.done} and did not come back within "
                        f"{self.rc.start_timeout_s:g} s; start it again (dvf up writes its argv in pids.json), "
                        f"or continue the whole run later with dvf up --resume DIR")
                raise OrchestratorError(f"no tick completed for {self.rc.stall_s:g} s (stuck at tick {self.done}); "
                                        f"is the plant process alive? see events.jsonl")
        bar.close()
        self.wall_s = time.perf_counter() - t0

    def stop(self) -> int:
        """Tell every process to stop, collect their byes, write summary.json."""
        total, wall = self.timeline.total, self.wall_s
        self.taking_costs = False
        self._collect_byes(total)
        rec = record(self.grid.name, self.rc.label, self.rc.trial, self.rc.experiment, self.costs)
        nodes = {w.split("/")[1]: d for w, d in self.byes.items() if w.startswith("node/")}
        bad = {w: d.get("bad", {}) for w, d in self.byes.items() if d.get("bad")}
        if self.svc.bad:
            bad["orchestrator/orchestrator"] = dict(self.svc.bad)
        path = write_summary(self.out, self.rc.experiment, [rec], wall, extra={
            "engine": "zenoh", "run_id": self.keys.run, "ticks_per_second": round(total / wall, 1) if wall else None,
            "nodes": nodes, "held_ticks": len(self.held), "bad_messages": bad,
            "agent_faults": [self.agent_faults[n] for n in sorted(self.agent_faults)],
            "severed": self.departures.severed(total),
            "may_differ_from_clean_run": self.departures.reasons(len(self.held), total),
            "tick_us": self.byes.get("plant/plant", {}).get("tick_us"),
            "cpu_seconds": {**{w: d.get("cpu_s") for w, d in self.byes.items()}, "orchestrator": cpu_seconds()},
            # The ticks' share of it (start-up taken off), the time from launch to ready, the peak memory.
            "tick_cpu_seconds": {w: round(d["cpu_s"] - d["start_cpu_s"], 3) for w, d in self.byes.items()
                                 if d.get("start_cpu_s") is not None and d.get("cpu_s") is not None},
            "startup_s": {w: d.get("startup_s") for w, d in self.byes.items()},
            "rss_mib": {w: d.get("rss_mib") for w, d in self.byes.items()}})
        self.events.write("done", ticks=total, wall_seconds=round(wall, 3), summary=str(path))
        if self.progress:
            print(f"run {self.keys.run}: {total} ticks in {wall:.1f} s ({total / wall:,.0f} ticks/s), "
                  f"eval avg cost {rec.eval_avg_cost}, wrote {path}", file=sys.stderr)
        return 0

    def after_stop(self) -> None:
        """Save the costs, then let the others go with a stop that names none.

        Not before: under `docker-compose up --abort-on-container-exit` the first process to end stops
        the rest, and by then the summary and the checkpoint must be written.
        """
        self.save_checkpoint()
        self._saved_last = True
        self._ctl("stop", self.timeline.total, expected=())

    def _collect_byes(self, total: int) -> None:
        """Stop every process, naming those whose bye is missing, until each has said it.

        The stop goes again every BYE_AGAIN_S, and a process it names says bye again; bounded by the bye
        timeout, or by BYE_GONE_S once every process still owing is gone. The stop that names none, which
        lets them go, comes after the summary (stop()).
        """
        deadline = time.monotonic() + BYE_TIMEOUT_S + BYE_PER_PROCESS_S * len(self.need)
        gone_since: float | None = None
        while True:
            owed = tuple(sorted(self.need.difference(self.byes)))
            now = time.monotonic()
            if not owed or now > deadline:
                return
            self._ctl("stop", total, expected=owed)
            if any(self.svc.members.alive(w) for w in owed):
                gone_since = None
            elif now - (gone_since := gone_since or now) > BYE_GONE_S:
                return
            self.wait(lambda: not (self.need.difference(self.byes)), BYE_AGAIN_S)

    def run(self) -> int:
        """The run; a run that cannot go on tells the plant and nodes to stop too."""
        try:
            return super().run()
        except OrchestratorError:
            self._ctl("stop", 0, expected=())  # let the plant and nodes exit too
            raise
        finally:
            self.events.close()


class LineProgress:
    """Progress as a plain line every `every_s` seconds, for logs (docker, files) where a bar is noise."""

    def __init__(self, total: int, desc: str, every_s: float = 10.0) -> None:
        self.total, self.desc, self.every_s = total, desc, every_s
        self.n = 0
        self.t0 = self._last = time.monotonic()

    def update(self, k: int) -> None:
        """Count k more ticks; print a line if one is due or the run is complete."""
        self.n += k
        now = time.monotonic()
        if now - self._last >= self.every_s or self.n >= self.total:
            self._last = now
            rate = self.n / max(now - self.t0, 1e-9)
            print(f"{self.desc}: tick {self.n}/{self.total} ({100 * self.n / max(self.total, 1):.0f}%), "
                  f"{rate:,.0f} ticks/s", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Nothing to clean up (the interface of tqdm)."""


def _bar(total: int, show: bool, desc: str):
    if show and not sys.stderr.isatty():
        return LineProgress(total, desc)
    from tqdm import tqdm

    return tqdm(total=total, unit="tick", unit_scale=True, disable=not show, desc=desc, dynamic_ncols=True,
                mininterval=0.5)


def main(tc: TransportConfig, rc: RunConfig, out_dir: Path, progress: bool = True) -> int:
    """Run the orchestrator of one distributed run (`dvf orchestrator`); 130 if stopped by a signal."""
    return serve(lambda svc: Orchestrator(svc, rc, out_dir, progress), tc, rc, "orchestrator", "orchestrator",
                 "orchestrator", stopped_code=130)
