"""The orchestrator process: admits processes, grants ticks, runs the phases, logs, writes the summary."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from dvf import checkpoint, wire
from dvf.service import Service, Stop, cpu_seconds, install_signal_handlers
from dvf.transport import TransportConfig
from orchestrator.config import RunConfig
from orchestrator.engine import RunSpec
from orchestrator.experiment import record, write_summary
from plant.grid import load_grid

WINDOW = 256  # ticks the plant may run ahead of the last cost the orchestrator has logged
BYE_TIMEOUT_S = 5.0
RESEND_AFTER_S = 3.0  # s without progress before asking the plant to resend costs


class OrchestratorError(RuntimeError):
    """A run that cannot go on; the message names the cause and the fix."""


class EventLog:
    """events.jsonl: one JSON object per line, flushed as written."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = path.open("a", buffering=1)
        self.t0 = time.time()

    def write(self, event: str, **data) -> None:
        """Append one event with a wall-clock timestamp."""
        self.f.write(json.dumps({"time": round(time.time(), 6), "event": event, **data}) + "\n")

    def close(self) -> None:
        """Close the file."""
        self.f.close()


class Orchestrator:
    """Admits the plant and every node, then paces the plant and records each tick's cost."""

    def __init__(self, svc: Service, rc: RunConfig, out_dir: Path, progress: bool) -> None:
        self.svc, self.rc, self.out = svc, rc, out_dir
        self.keys = svc.keys
        self.grid = load_grid(rc.grid)
        self.p = rc.experiment.protocol
        self.names = self.grid.distributors
        self.events = EventLog(out_dir / "events.jsonl")
        self.progress = progress
        self.ready: dict[str, str] = {}  # "role/id" -> instance
        self.byes: dict[str, dict] = {}
        self.plant_instances: set[str] = set()
        self.granted = 0
        self.costs: np.ndarray | None = None
        self.ckpt = Path(rc.checkpoint_dir) / "orchestrator.ckpt" if rc.checkpoint_dir else None
        self.bad_reports: dict[str, dict] = {}

    def _ckpt_meta(self) -> dict:
        return {"role": "orchestrator", "id": "orchestrator", "digest": self.rc.digest()}

    def save_checkpoint(self) -> None:
        """Write the costs gathered so far and the grant (no-op without a directory or before start)."""
        if self.ckpt is None or self.costs is None:
            return
        self.ckpt.parent.mkdir(parents=True, exist_ok=True)
        checkpoint.save(self.ckpt, {"costs": self.costs}, {**self._ckpt_meta(), "granted": self.granted})

    def _restore(self, costs: np.ndarray) -> int | None:
        """Costs and grant of a run this orchestrator already started; returns the grant or None."""
        if self.ckpt is None:
            return None
        got = checkpoint.guard(self.ckpt, self._ckpt_meta(), shapes={"costs": costs.shape})
        if got is None:
            return None
        costs[...] = got[0]["costs"]
        self.granted = int(got[1]["granted"])
        self.events.write("restore", who="orchestrator/orchestrator", granted=self.granted,
                          ticks=int(np.count_nonzero(~np.isnan(costs))))
        return self.granted

    @property
    def plant_alive(self) -> bool:
        """Whether a plant instance holds a liveliness token now."""
        return bool(self.plant_instances)

    def _ctl(self, cmd: str, until: int) -> None:
        self.svc.put(self.keys.ctl, wire.Control(self.keys.run, 0, "orchestrator", cmd=cmd, until=until,
                                                 expected=self.names))

    def _handle(self, item, costs: np.ndarray | None = None, held: list | None = None) -> None:
        svc, ev = self.svc, self.events
        if item.tag == "alive":
            try:
                role, ident, inst = self.keys.parse_alive(item.key)
            except wire.WireError:
                return
            ev.write("leave" if item.delete else "join", role=role, id=ident, instance=inst)
            if role == "plant":
                live = self.plant_instances
                (live.discard if item.delete else live.add)(inst)
            return
        if item.tag == "log":
            m = svc.accept(item, wire.Log, "@key")
            if m is None:
                return
            who = "/".join(item.key.split("/")[-2:])
            if m.event == "ready":
                digest = m.data.get("digest")
                if digest != self.rc.digest():
                    raise OrchestratorError(
                        f"{who} runs a different configuration (digest {digest}, mine {self.rc.digest()}); "
                        f"start every process with the same --grid, --algorithm, --seed, --trial, steps and --run-id")
                inst = str(m.data.get("instance"))
                if self.ready.get(who) != inst:
                    ev.write("ready", who=who, instance=inst)
                    if who == "plant/plant" and self.granted:
                        self._ctl("grant", self.granted)  # a restarted plant needs its grant again
                self.ready[who] = inst
            else:
                if m.event == "bye":
                    self.byes[who] = m.data
                # A sender's data never overrides the record's own fields.
                ev.write(m.event, who=who, tick=m.tick,
                         **{k: v for k, v in m.data.items() if k not in ("time", "event", "who", "tick")})
            return
        if item.tag == "cost":
            m = svc.accept(item, wire.Cost, "plant")
            if m is None:
                return
            if costs is not None and 0 <= m.tick and m.tick + len(m.costs) <= costs.size:
                costs[m.tick : m.tick + len(m.costs)] = m.costs
                for k, c in enumerate(m.costs):
                    t = m.tick + k
                    who = m.held.get(str(t))
                    ev.write("cost", tick=t, cost=c, **({"held": who} if who else {}))
                    if who and held is not None:
                        held.append((t, who))

    def run(self) -> int:
        """Admit, run every tick, collect byes, write summary.json; returns an exit code."""
        svc, keys, total = self.svc, self.keys, self.p.total_steps
        svc.subscribe(keys.cost, "cost")
        svc.subscribe(keys.log_all, "log")
        svc.watch_liveliness(keys.alive_all)
        svc.publisher(keys.ctl)
        svc.announce()
        self.events.write("run", run=keys.run, grid=self.grid.name, algorithm=self.rc.algorithm,
                          trial=self.rc.trial, seed=self.p.seed, learn_steps=self.p.learn_steps,
                          eval_steps=self.p.eval_steps, digest=self.rc.digest())
        need = {"plant/plant", *(f"node/{n}" for n in self.names)}
        costs = np.full(total, np.nan)
        restored = self._restore(costs)
        deadline = time.monotonic() + self.rc.start_timeout_s
        while restored is None and not need <= set(self.ready):
            left = deadline - time.monotonic()
            if left <= 0:
                missing = sorted(need - set(self.ready))
                raise OrchestratorError(f"still waiting for {', '.join(missing)} after {self.rc.start_timeout_s:g} s; "
                                        f"start them with the same --run-id {keys.run} and --connect to this process")
            item = svc.get(min(left, 0.5))
            if item is not None:
                self._handle(item)
        t0 = time.perf_counter()
        if restored is None:
            self.granted = granted = min(total, WINDOW)
            self._ctl("start", granted)
            self.events.write("phase", phase="learn" if self.p.learn_steps else "eval", tick=0)
        else:
            granted = self.granted  # carry on: the plant and nodes already run (or restore too)
            self._ctl("grant", granted)
        self.costs = costs
        held: list = []
        done = 0
        bar = _bar(total, self.progress, f"{self.grid.name}/{self.rc.algorithm}")
        # A cut link can freeze zenoh's receive threads for up to 10 s (its socket linger), so give
        # up only well after that; before, ask the plant for costs that may have been lost.
        stall = max(30.0, 3 * self.rc.tick_timeout_s)
        last_progress = last_resend = time.monotonic()
        while done < total:
            item = svc.get(0.5)
            if item is not None:
                self._handle(item, costs, held)
            new_done = done
            while new_done < total and not np.isnan(costs[new_done]):
                new_done += 1
            if new_done > done:
                if done < self.p.learn_steps <= new_done:
                    self.events.write("phase", phase="eval", tick=self.p.learn_steps)
                bar.update(new_done - done)
                prev, done = done, new_done
                last_progress = time.monotonic()
                if granted < total and granted - done < WINDOW // 2:
                    self.granted = granted = min(total, done + WINDOW)
                    self._ctl("grant", granted)
                every = self.rc.checkpoint_every
                if every and done // every > prev // every:
                    self.save_checkpoint()
                continue
            now = time.monotonic()
            if now - max(last_progress, last_resend) > RESEND_AFTER_S and self.plant_alive:
                last_resend = now
                self._ctl("resend", done)
                self.events.write("resend", tick=done)
            if now - last_progress > stall:
                if not self.plant_alive and time.monotonic() - last_progress < self.rc.start_timeout_s:
                    continue  # the plant is gone: give it until the start timeout to come back
                raise OrchestratorError(f"no tick completed for {stall:g} s (stuck at tick {done}); "
                                        f"is the plant process alive? see events.jsonl")
        bar.close()
        wall = time.perf_counter() - t0
        self._ctl("stop", total)
        bye_deadline = time.monotonic() + BYE_TIMEOUT_S
        while len(self.byes) < len(need) and time.monotonic() < bye_deadline:
            item = svc.get(0.1)
            if item is not None:
                self._handle(item)
        rec = record(self.grid.name, RunSpec(self.rc.algorithm, self.rc.trial), self.rc.experiment, costs)
        nodes = {w.split("/")[1]: d for w, d in self.byes.items() if w.startswith("node/")}
        bad = {w: d.get("bad", {}) for w, d in self.byes.items() if d.get("bad")}
        if svc.bad:
            bad["orchestrator/orchestrator"] = dict(svc.bad)
        path = write_summary(self.out, self.rc.experiment, [rec], wall, extra={
            "engine": "zenoh", "run_id": keys.run, "ticks_per_second": round(total / wall, 1) if wall else None,
            "nodes": nodes, "held_ticks": len(held), "bad_messages": bad,
            "tick_us": self.byes.get("plant/plant", {}).get("tick_us"),
            "cpu_seconds": {**{w: d.get("cpu_s") for w, d in self.byes.items()}, "orchestrator": cpu_seconds()}})
        self.events.write("done", ticks=total, wall_seconds=round(wall, 3), summary=str(path))
        if self.progress:
            print(f"run {keys.run}: {total} ticks in {wall:.1f} s ({total / wall:,.0f} ticks/s), "
                  f"eval avg cost {rec.eval_avg_cost}, wrote {path}", file=sys.stderr)
        return 0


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
    """Run the orchestrator of one distributed run (`dvf orchestrator`)."""
    install_signal_handlers()
    orch = None
    try:
        with Service(tc, rc.run_id, "orchestrator", "orchestrator") as svc:
            orch = Orchestrator(svc, rc, out_dir, progress)
            try:
                return orch.run()
            except OrchestratorError:
                orch._ctl("stop", 0)  # let the plant and nodes exit too
                raise
            finally:
                orch.save_checkpoint()
    except Stop:
        return 130
    finally:
        if orch is not None:
            orch.events.close()
