"""`dvf watch`: a live view of a running grid, in the terminal or (--web) in the browser.

The run is found by its output directory or joined from any host; with --web a run that has ended is
replayed from its files.

It only subscribes: it declares no token and publishes nothing, and what Zenoh's threads hand it is
stored without waiting and in bounded space (Latest), so a slow terminal or page never holds the run up.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import os
import queue
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dvf import wire
from dvf.cli.launcher import is_pids_table
from dvf.config import ProtocolConfig
from dvf.errors import DvfError, UsageError
from dvf.roles import flags
from dvf.session import Item, Service
from dvf.signals import Stop, install_signal_handlers
from dvf.transport import TransportConfig, TransportError, unix_socket_path
from dvf.web.replay import EventsFile, final_figures, finite, run_event
from dvf.web.state import Model
from plant.grid import Grid, load_grid

DEFAULT_RUN_DIR = "runs/up"  # dvf up's default --out
RENDER_S = 0.5  # s between two redraws (and two looks at the run's processes)
COSTS_KEPT = 4000  # cost messages (each of one or more ticks) kept between two looks; older ones dropped
LOGS_KEPT = 256  # log messages kept between two looks
START_POLL_S = 0.05  # s between looks for the socket of a run still starting
WEB_PORT = 8765  # --web's default port


class Latest:
    """The watcher's inbox: zenoh's threads put into it without ever waiting, and it stays bounded.

    A slow reader (a terminal that scrolls slowly, a paused one) must not back-pressure zenoh: a
    receiving thread that waits stops reading its links, and a sender's blocking puts would wait with
    it. So costs and logs go into bounded deques (the oldest dropped), liveliness changes (a few per
    process) into a queue, and anything else (the nodes' values, every tick) keeps only its latest
    sample per key.
    """

    KEEP_ALL = {wire.Cost.KIND: COSTS_KEPT, wire.Log.KIND: LOGS_KEPT}

    def __init__(self) -> None:
        self.changes: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self.kept = {tag: collections.deque(maxlen=n) for tag, n in self.KEEP_ALL.items()}
        self.latest: dict[str, Item] = {}

    def put(self, item: Item) -> None:
        """Called on zenoh's thread: O(1), never blocks."""
        if item.tag == "alive":
            self.changes.put(item)
        elif item.tag in self.kept:
            self.kept[item.tag].append(item)
        else:
            self.latest[item.key] = item

    def drain(self) -> list[Item]:
        """Everything put since the last drain (membership changes first)."""
        out = []
        while True:
            try:
                out.append(self.changes.get_nowait())
            except queue.Empty:
                break
        for kept in self.kept.values():
            while kept:
                out.append(kept.popleft())
        while self.latest:
            try:
                out.append(self.latest.popitem()[1])
            except KeyError:  # emptied between the test and the pop
                break
        return out


class View:
    """What the watcher has seen of one run."""

    def __init__(self) -> None:
        self.alive: dict[str, set[str]] = {}  # the watching service's membership: "role/id" -> live instances
        self.values: dict[str, tuple[int, float | None]] = {}
        self.costs: list[tuple[float, int, float]] = []  # (arrival, tick, cost)
        self.last_event = ""

    def render(self, run: str) -> str:
        """The view as text."""
        now = time.monotonic()
        recent = [c for c in self.costs if now - c[0] < 5.0]
        rate = (recent[-1][1] - recent[0][1]) / max(1e-9, recent[-1][0] - recent[0][0]) if len(recent) > 1 else 0.0
        tick, cost = (self.costs[-1][1], self.costs[-1][2]) if self.costs else (None, None)
        avg = sum(c[2] for c in self.costs[-300:]) / len(self.costs[-300:]) if self.costs else None
        lines = [f"run {run}: tick {tick}, {rate:,.0f} ticks/s, cost {cost if cost is None else f'{cost:.3f}'}, "
                 f"mean of the last 300 ticks {avg if avg is None else f'{avg:.3f}'}"]
        for who in sorted(w for w in self.alive if not w.startswith("watch/")):
            up = "up  " if self.alive[who] else "DOWN"
            v = self.values.get(who.split("/")[-1])
            lines.append(f"  {who:<28} {up}  {_value_text(v)}")
        if self.last_event:
            lines.append(f"  last event: {self.last_event}")
        return "\n".join(lines)

    def on_cost(self, m: wire.Cost, key: str) -> None:
        """Costs of ticks, as they arrive."""
        now = time.monotonic()
        self.costs += [(now, m.tick + k, c) for k, c in enumerate(m.costs)]
        self.costs = self.costs[-4000:]

    def on_value(self, m: wire.Neighbour, key: str) -> None:
        """A node's latest V_i(x')."""
        if m.tick >= self.values.get(m.sender, (-1, 0.0))[0]:
            self.values[m.sender] = (m.tick, m.value)

    def on_log(self, m: wire.Log, key: str) -> None:
        """The latest event of any process."""
        if m.event != "ready":
            self.last_event = f"{m.event} from {m.sender} at tick {m.tick}"


def _value_text(v: tuple[int, float | None] | None) -> str:
    """A node's latest V_i(x') for the status lines (None: its agent is out)."""
    if v is None:
        return ""
    return f"V = {'out':>9} at tick {v[0]}" if v[1] is None else f"V = {v[1]:9.3f} at tick {v[0]}"


# ---- a run found by its directory ------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """What to watch: a run id, where to join it, and (for a run found by its directory) its processes."""

    run: str
    connect: tuple[str, ...]
    mode: str
    run_dir: Path | None = None
    rows: tuple[dict, ...] = ()  # pids.json's rows whose processes tell whether the run still goes on


def read_pids(run_dir: Path) -> list[dict]:
    """RUN_DIR/pids.json's rows; UsageError (naming the file and the fix) if it is missing or not dvf up's."""
    path = run_dir / "pids.json"
    fix = (f"give the --out directory of a dvf up run (default {DEFAULT_RUN_DIR}), or --connect ENDPOINT and "
           f"--run-id ID for a run elsewhere")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file; {fix}" if run_dir.is_dir() else
                         f"{run_dir}: no such directory; {fix}") from None
    except OSError as e:
        raise UsageError(f"{path}: cannot read it ({e.strerror}); {fix}") from None
    try:
        rows = json.loads(text)
    except ValueError as e:
        raise UsageError(f"{path}: not JSON ({e}); it is not a pids.json written by dvf up: {fix}") from None
    if not is_pids_table(rows) or sum(r["role"] == "orchestrator" for r in rows) != 1:
        raise UsageError(f"{path}: not a pids.json written by dvf up (a list of rows with role, id, pid and argv, "
                         f"one of them the orchestrator's); {fix}")
    return rows


def flag_of(argv: list[str], flag: str) -> str | None:
    """The value after the first `flag` in a command line, or None."""
    return argv[argv.index(flag) + 1] if flag in argv[:-1] else None


def run_id_of(run_dir: Path, rows: list[dict]) -> str | None:
    """The run id: the orchestrator's --run-id, else summary.json's run_id, else events.jsonl's run event."""
    orchestrator = next(r for r in rows if r["role"] == "orchestrator")
    run = flag_of(orchestrator["argv"], "--run-id")
    if run:
        return run
    try:
        run = json.loads((run_dir / "summary.json").read_text()).get("run_id")
    except (OSError, ValueError, AttributeError):
        run = None
    if isinstance(run, str) and run:
        return run
    try:
        with (run_dir / "events.jsonl").open() as f:
            first = json.loads(f.readline())
        run = first.get("run") if first.get("event") == "run" else None
    except (OSError, ValueError, AttributeError):
        run = None
    return run if isinstance(run, str) and run else None


def running(row: dict) -> bool | None:
    """Whether the process of a pids.json row still runs (None if the row has no pid).

    On Linux its command line must match the row's too, so a pid the system has since given to
    another process does not count (nor does a zombie, whose command line is empty).
    """
    pid = row.get("pid")
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return None
    if os.path.isdir("/proc/self"):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            return False
        return cmdline.split(b"\0")[1:-1] == [a.encode() for a in row["argv"][1:]]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def still_running(target: Target) -> bool:
    """Whether any process of the run goes on (True if pids.json cannot tell)."""
    states = [running(r) for r in target.rows]
    return not target.rows or any(s is None or s for s in states)


def endpoints_of(rows: list[dict]) -> tuple[tuple[str, ...], str]:
    """(endpoints, zenoh mode) to join the run of these pids.json rows from this machine.

    Through a router: its client. A mesh: a peer linked to the orchestrator's --listen endpoint and to
    those of the other processes that run and listen on a fixed one (unix sockets), as gossip would.
    """
    router = next((r for r in rows if r["role"] == "router"), None)
    if router is not None and flag_of(router["argv"], "--listen"):
        return (flag_of(router["argv"], "--listen"),), "client"
    orchestrator = next(r for r in rows if r["role"] == "orchestrator")
    argv = orchestrator["argv"]
    if flag_of(argv, "--listen") is None:  # a client of a router dvf up did not start
        return tuple(e for e in [flag_of(argv, "--connect")] if e), "client"
    eps = [flag_of(argv, "--listen")]
    for r in rows:
        ep = flag_of(r["argv"], "--listen")
        if r is not orchestrator and ep and not ep.endswith(":0") and running(r) is not False and ep not in eps:
            eps.append(ep)
    return tuple(eps), "peer"


def target_of(args: argparse.Namespace) -> Target:
    """What the flags ask to watch; UsageError for a combination that names no run."""
    if args.run_dir is None and args.connect:
        if not args.run_id:
            raise UsageError("--connect needs --run-id (the run id is in summary.json and in the orchestrator's "
                             "first line), or give the run's directory, RUN_DIR")
        return Target(flags.check_run_id(args.run_id), tuple(args.connect), args.mode or "client")
    run_dir = Path(args.run_dir if args.run_dir is not None else DEFAULT_RUN_DIR)
    rows = read_pids(run_dir)
    run = args.run_id or run_id_of(run_dir, rows)
    if not run:
        raise UsageError(f"{run_dir / 'pids.json'}: the orchestrator's command line has no --run-id, and neither "
                         f"summary.json nor events.jsonl names the run; give --run-id")
    if args.connect:  # elsewhere than pids.json says: its processes tell nothing of that run
        return Target(flags.check_run_id(run), tuple(args.connect), args.mode or "client", run_dir)
    eps, mode = endpoints_of(rows)
    if not eps:
        raise UsageError(f"{run_dir / 'pids.json'}: no endpoint to join in the orchestrator's command line; "
                         f"give --connect")
    return Target(flags.check_run_id(run), eps, args.mode or mode, run_dir, tuple(rows))


def ended_line(target: Target) -> str:
    """One line for a run found by its directory whose processes have all ended: its result, if it wrote one."""
    where, path = f"run {target.run} ({target.run_dir})", target.run_dir / "summary.json"
    try:
        summary = json.loads(path.read_text())
        run = summary["runs"][0]
        result = (f"{run['grid']}/{run['algorithm']} trial {run['trial']}: eval avg cost {run['eval_avg_cost']}, "
                  f"{summary.get('ticks_per_second')} ticks/s, cost_series_sha256 {run['cost_series_sha256'][:16]}...")
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return (f"{where} is not running and has no readable summary.json: it was stopped or failed; see "
                f"{target.run_dir / 'events.jsonl'} and logs/, and continue it with dvf up --resume {target.run_dir}")
    return f"{where} has ended: {result}"


def wait_for_socket(target: Target, timeout_s: float) -> None:
    """While the run still starts: until the first endpoint's socket file exists (a tcp endpoint: at once)."""
    path = unix_socket_path(target.connect[0])
    if path is not None and not path.exists():
        print(f"dvf watch: run {target.run} is starting; waiting for {path}", file=sys.stderr, flush=True)
    deadline = time.monotonic() + timeout_s
    while path is not None and not path.exists() and time.monotonic() < deadline and still_running(target):
        time.sleep(START_POLL_S)


# ---- the view --------------------------------------------------------------------------------------


def main(tc: TransportConfig, run: str, seconds: float | None = None, target: Target | None = None) -> int:
    """Show the run until Ctrl-C, for `seconds`, or (a run found by its directory) until it ends; an exit code."""
    if target is not None and target.rows and not still_running(target):
        print(ended_line(target), flush=True)
        return 0
    install_signal_handlers()
    view = View()
    keys = wire.Keys(run)
    tty = sys.stdout.isatty()
    end = None
    inbox = Latest()
    ended = False
    try:
        if target is not None and target.rows:
            wait_for_socket(target, tc.connect_timeout_s)
        with Service(tc, run, "watch", "watch", inbox=inbox) as svc:  # type: ignore[arg-type]  # a duck-typed inbox
            view.alive = svc.members.live
            svc.route(keys.cost, wire.Cost, "plant", view.on_cost)
            svc.route(keys.nb("*"), wire.Neighbour, "@key", view.on_value)
            svc.route(keys.log_all, wire.Log, "@key", view.on_log)
            svc.watch_members()
            end = None if seconds is None else time.monotonic() + seconds  # from the moment it can see
            while True:
                now = time.monotonic()
                if end is not None and now >= end:
                    break
                time.sleep(RENDER_S if end is None else max(0.0, min(RENDER_S, end - now)))
                svc.beat()
                for item in inbox.drain():
                    svc.dispatch(item)
                text = view.render(run)
                print(("\x1b[H\x1b[2J" if tty else "") + text + ("" if tty else "\n"), flush=True)
                if target is not None and target.rows and not still_running(target):
                    ended = True
                    break
    except TransportError:
        if target is not None and target.rows and not still_running(target):
            ended = True  # it ended while this watcher was joining it
        else:
            raise
    except Stop:
        pass
    if ended:
        print(ended_line(target), flush=True)
    return 0


# ---- the browser view (--web) -----------------------------------------------------------------------
# dvf.web holds the page's model and server (the server library is imported there, and only in --web mode);
# here, what only this layer may know: the grid and its drawing, the run's files and processes, the wire.

# The per-tick keys of each node (obs, nb, req and a group's obss, reqs) reach a page at most this often: Zenoh
# drops the rest on the way in (downsampling), before they cost this process a Python callback each. A page
# shows the latest value a few times a second; every cost still comes in (the chart wants each tick).
SAMPLE_HZ = 8.0
ORACLE_RESTARTS = 200  # dvf oracle's default: the page shows the bound dvf oracle prints
SYMBOL_SHARE = 0.3  # a symbol's radius as a share of the shortest distance between two buses: none overlap


def scene_of(grid: Grid, run: str, algorithm: str, learn: int, evals: int) -> dict:
    """The page's fixed part: every bus where grid_X.png has it, every line, each distributor's table size."""
    from dvf.cli.report import _grid_title, grid_xy

    xy = grid_xy(grid)
    names, nd, nu = grid.bus_names, grid.n_dist, grid.n_unknown
    gaps = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(gaps, np.inf)
    lines = [{"id": int(lid), "a": names[a], "b": names[b], "kind": "D" if b < nd else "C" if b < nu else "P"}
             for lid, a, b in zip(grid.line_ids, grid.line_a.tolist(), grid.line_b.tolist(), strict=True)]
    nodes = []
    for i, name in enumerate(names):
        node = {"id": name, "x": round(float(xy[i, 0]), 6), "y": round(float(xy[i, 1]), 6)}
        if i < nd:
            node |= {"kind": "D", "states": int(grid.n_states[i]), "actions": int(grid.n_actions[i]),
                     "lines": sorted(ln["id"] for ln in lines if name in (ln["a"], ln["b"]))}
        elif i < nu:
            node |= {"kind": "C", "v_des": float(grid.city_v_des_volt[i - nd])}
        else:
            node |= {"kind": "P", "volt": float(grid.provider_volt[i - nu])}
        nodes.append(node)
    return {"run": run, "grid": grid.name, "title": _grid_title(grid), "algorithm": algorithm,
            "learn_steps": learn, "eval_steps": evals, "n_levels": grid.physics.n_levels,
            "r": round(SYMBOL_SHARE * float(gaps.min()) if len(names) > 1 else 0.3, 4), "nodes": nodes,
            "lines": lines}


def _orchestrator_argv(target: Target) -> list[str]:
    return next((r["argv"] for r in target.rows if r["role"] == "orchestrator"), [])


def web_grid(args: argparse.Namespace, target: Target) -> Grid:
    """The run's grid: --grid, else the orchestrator's, events.jsonl's or the run id's; UsageError if none loads.

    A relative path in the orchestrator's command line is also tried from its working directory.
    """
    info = run_event(target.run_dir) if target.run_dir is not None else None
    tries = [args.grid] if args.grid else [flag_of(_orchestrator_argv(target), "--grid"),
                                           (info or {}).get("grid"), target.run.split("-")[0]]
    orch = next((r for r in target.rows if r["role"] == "orchestrator"), None)
    for name in [t for t in tries if isinstance(t, str) and t]:
        where = [name]
        if orch is not None and running(orch) and not Path(name).is_absolute():
            where.append(f"/proc/{orch['pid']}/cwd/{name}")
        for w in where:
            try:
                return load_grid(w)
            except DvfError:
                if args.grid:
                    raise
    raise UsageError(f"run {target.run}: cannot tell its grid ({', '.join(str(t) for t in tries if t)} do not "
                     f"load from here); give --grid, the name or file dvf up was given")


def run_length(args: argparse.Namespace, target: Target) -> tuple[str, int, int]:
    """(algorithm, learning ticks, evaluation ticks): flags, else events.jsonl, else pids.json, else defaults."""
    info = (run_event(target.run_dir) if target.run_dir is not None else None) or {}
    argv = _orchestrator_argv(target)
    default = ProtocolConfig()

    def pick(flag: str, field: str, fallback):
        given = getattr(args, field, None)
        value = given if given is not None else info.get(field)
        value = value if value is not None else flag_of(argv, flag)
        return fallback if value is None else value

    algorithm = str(pick("--algorithm", "algorithm", target.run.split("-")[1] if "-" in target.run else "dvf"))
    return algorithm, int(pick("--learn-steps", "learn_steps", default.learn_steps)), int(
        pick("--eval-steps", "eval_steps", default.eval_steps))


def sampled(tc: TransportConfig, keys: wire.Keys, nodes: list[str], groups: list[str]) -> TransportConfig:
    """`tc` with Zenoh's ingress downsampling of the nodes' and groups' per-tick keys to SAMPLE_HZ each.

    The rules go in a config file of their own, beside what --zenoh-config has (read as JSON, which is what
    dvf acl writes); one that is not plain JSON (JSON5 with comments) is used as it is, without them.
    """
    rules = [{"key_expr": k, "freq": SAMPLE_HZ} for n in nodes for k in (keys.obs(n), keys.nb(n), keys.req(n))]
    rules += [{"key_expr": k, "freq": SAMPLE_HZ} for g in groups for k in (keys.obss(g), keys.reqs(g))]
    doc: dict = {}
    if tc.config_file:
        try:
            doc = json.loads(Path(tc.config_file).read_text())
        except (OSError, ValueError):
            return tc
    doc["downsampling"] = [*doc.get("downsampling", []),
                           {"id": "dvf-watch", "flows": ["ingress"], "messages": ["put"], "rules": rules}]
    fd, path = tempfile.mkstemp(prefix="dvf-watch-", suffix=".json5")
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f)
    return replace(tc, config_file=path)


class WebFeed:
    """A live page's side of the run: the wire, stored by Latest without waiting, fed to the model each flush."""

    def __init__(self, model: Model, tc: TransportConfig, target: Target, events: EventsFile | None) -> None:
        self.model, self.tc, self.target, self.events = model, tc, target, events
        self.inbox = Latest()
        self.svc: Service | None = None

    def route(self, svc: Service) -> None:
        """Subscribe to what the page shows: values, requests, observations, costs, events, tokens, the end."""
        m, keys = self.model, wire.Keys(self.target.run)
        svc.route(keys.cost, wire.Cost, "plant", lambda c, k: m.on_costs(c.tick, c.costs, c.held))
        svc.route(keys.nb("*"), wire.Neighbour, "@key", lambda v, k: m.on_value(v.sender, v.tick, v.value, v.reward))
        svc.route(keys.req("*"), wire.Request, "@key", lambda r, k: m.on_request(r.sender, r.tick, r.requests))
        svc.route(keys.reqs("*"), wire.Requests, "@key",
                  lambda g, k: [m.on_request(r.sender, r.tick, r.requests) for r in g.entries()])
        svc.route(keys.obs("*"), wire.Obs, "plant",
                  lambda o, k: m.on_obs(k.rsplit("/", 1)[-1], o.tick, o.v_own_volt, o.lines))
        svc.route(keys.obss("*"), wire.Observations, "plant",
                  lambda g, k: [m.on_obs(n, o.tick, o.v_own_volt, o.lines) for n, o in g.entries()])
        svc.route(keys.log_all, wire.Log, "@key",
                  lambda e, k: m.on_log("/".join(k.split("/")[-2:]), e.event, e.tick, e.data))
        svc.route(keys.ctl, wire.Control, "orchestrator", self._on_control)
        svc.watch_members(lambda c: m.on_member(c.who, not c.gone, c.instance, c.new_instance))

    def _on_control(self, c: wire.Control, key: str) -> None:
        if c.cmd == "stop" and not c.expected and not self.target.rows:  # the end of a run with no files here
            self.model.finish(None)

    def drain(self) -> None:
        """Before each flush: hand what came in to the model; messages that break the contract become events."""
        svc = self.svc
        if svc is None:
            return
        svc.beat()
        before, keys = collections.Counter(svc.bad), collections.Counter()
        for item in self.inbox.drain():
            n = svc.bad.total()
            svc.dispatch(item)
            if svc.bad.total() != n:
                keys[item.key.removeprefix(f"dvf/{self.target.run}/")] += 1
        if keys:
            why = ", ".join(f"{r} {k}" for r, k in sorted((svc.bad - before).items()))
            for key, k in sorted(keys.items()):
                self.model.event("bad", key, None, f"{k} dropped by this watcher ({why})")

    async def run(self, stop: asyncio.Event) -> None:
        """Join the run, follow it until it ends (its processes are gone) or the server stops, then leave."""
        loop, target = asyncio.get_running_loop(), self.target
        if target.rows:
            await loop.run_in_executor(None, wait_for_socket, target, self.tc.connect_timeout_s)
        tc = sampled(self.tc, wire.Keys(target.run), self.model.dists,
                     [r["id"] for r in target.rows if r["role"] == "node" and "-" in r["id"]])
        svc = Service(tc, target.run, "watch", "watch", inbox=self.inbox)  # type: ignore[arg-type]
        try:
            await loop.run_in_executor(None, svc.__enter__)
        except TransportError:
            if not (target.rows and not still_running(target)):
                raise
            return await self._ended(loop)  # it ended while this watcher was joining it
        finally:
            if tc.config_file != self.tc.config_file:  # zenoh has read it by now
                os.unlink(tc.config_file)
        try:
            self.route(svc)
            self.svc, self.model.status = svc, "live"
            while not stop.is_set() and self.model.status == "live":
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 1.0)
                if self.events is not None:  # costs and events this watcher missed on the wire
                    self.events.feed(self.model, await loop.run_in_executor(None, self.events.read))
                if target.rows and not still_running(target):
                    break
        finally:
            self.svc = None
            await loop.run_in_executor(None, svc.__exit__, None, None, None)
        if target.rows and not still_running(target):
            await self._ended(loop)

    async def _ended(self, loop: asyncio.AbstractEventLoop) -> None:
        if self.events is not None:
            self.events.feed(self.model, await loop.run_in_executor(None, self.events.read))
        final = final_figures(self.target.run_dir)
        if final is None:
            self.model.note = (f"stopped or failed: no summary.json; continue it with dvf up --resume "
                               f"{self.target.run_dir}")
        self.model.finish(final)


# The oracle's child lowers its own priority before it runs dvf oracle (a preexec_fn is unsafe beside threads):
# CPU only when nothing else wants it (SCHED_IDLE; else nice 19).
IDLE_THEN_DVF = ("import os, runpy, sys\n"
                 "try:\n    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\n"
                 "except (AttributeError, OSError):\n    os.nice(19)\n"
                 "sys.argv = ['dvf', *sys.argv[1:]]\nrunpy.run_module('dvf', run_name='__main__')\n")


def oracle_task(model: Model, grid_file: str):
    """A task: the grid's `dvf oracle` bound into the model, from a child at the lowest priority.

    A big grid's search takes a minute of CPU, which must not be taken from the run; the child is killed
    if the server stops first.
    """
    async def run(stop: asyncio.Event) -> None:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", IDLE_THEN_DVF, "oracle", "--grid", grid_file, "--restarts", str(ORACLE_RESTARTS),
            "--json", stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL)
        result, stopped = asyncio.ensure_future(proc.communicate()), asyncio.ensure_future(stop.wait())
        await asyncio.wait({result, stopped}, return_when=asyncio.FIRST_COMPLETED)
        stopped.cancel()
        if not result.done():
            proc.kill()
            await result
            return
        try:
            found = json.loads(result.result()[0])
            model.oracle = {"best_cost": finite(float(found["best_cost"])), "method": str(found["method"])}
        except (ValueError, KeyError, TypeError):
            model.oracle = {"best_cost": None, "method": "dvf oracle failed"}
    return run


def web_target(args: argparse.Namespace) -> Target:
    """What to show: a run found as for the terminal, or a finished run's directory without pids.json.

    (A run directory copied from a compose volume, say: its events.jsonl names the run.)
    """
    run_dir = Path(args.run_dir) if args.run_dir is not None else None if args.connect else Path(DEFAULT_RUN_DIR)
    if run_dir is not None and not args.connect and not (run_dir / "pids.json").exists():
        info = run_event(run_dir)
        if info is not None:
            return Target(flags.check_run_id(args.run_id or str(info.get("run"))), (), "client", run_dir)
    return target_of(args)


def cmd_web(args: argparse.Namespace) -> int:
    """`dvf watch --web`: serve the live view of a run (or the replay of one that has ended) until stopped."""
    try:
        from dvf.web import server
    except ImportError as e:
        raise UsageError(f"dvf watch --web needs the web extra ({e.name} is missing): pip install 'dvf[web]'") from None
    target = web_target(args)
    live = not (target.run_dir is not None and (not target.rows or not still_running(target)))
    grid = web_grid(args, target)
    model = Model(scene_of(grid, target.run, *run_length(args, target)), "connecting" if live else "replay")
    events = EventsFile(target.run_dir / "events.jsonl") if target.run_dir is not None else None
    if events is not None:
        events.read_into(model)  # the run so far: the chart starts at tick 0
    tasks = [oracle_task(model, str(grid.source))]
    before = None
    if live:
        tc = replace(flags.transport_config(args), mode=target.mode, connect=target.connect)
        feed = WebFeed(model, tc, target, events)
        tasks.append(feed.run)
        before = feed.drain
    else:
        model.finish(final_figures(target.run_dir), "replay")
    try:
        sock = server.listen(args.port)
    except OSError as e:
        raise UsageError(f"--port {args.port}: cannot listen on 127.0.0.1:{args.port} ({e.strerror}); give "
                         f"another --port (0: any free one)") from None
    what = "live view" if live else "replay"

    def started(url: str) -> None:
        print(f"dvf watch: the {what} of run {target.run} at {url} (Ctrl-C to stop)", flush=True)

    server.serve(server.Server(model, before), sock, tuple(tasks), args.seconds, started)
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """A live view of a running grid; subscribes only."""
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds:g}: give a positive number of seconds")
    if args.web:
        return cmd_web(args)
    target = target_of(args)
    tc = replace(flags.transport_config(args), mode=target.mode, connect=target.connect)
    return main(tc, target.run, args.seconds, target)


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf watch`."""
    p = flags.add_command(
        sub, "watch", "a live view of a running grid, in the terminal or the browser (subscribes only)",
        "A live view of one distributed run, redrawn twice a second: its tick, ticks per second and cost, "
        "each process and whether it is up, and each node's latest value. Give the run's output directory "
        f"(dvf up's --out, default {DEFAULT_RUN_DIR}): the endpoint to join and the run id come from its "
        "pids.json, over unix sockets or TCP, and a run that has ended prints its result in one line instead. "
        "For a run on other hosts give --connect and --run-id. With --web it serves the view as a page at "
        "http://127.0.0.1:PORT/ instead (needs the web extra): the grid drawn as dvf table draws it, each "
        "distributor up, holding or away, lines by resistor level, cities by voltage shortfall, the progress, "
        "the cost per tick beside the oracle's bound, and the events; a run that has ended is replayed from "
        "its events.jsonl and summary.json. It only subscribes: it publishes nothing, holds no place in the "
        "run, and a slow terminal or browser never holds the run up.",
        [f"dvf watch {DEFAULT_RUN_DIR} --web --port 8765",
         "dvf watch --connect tcp/10.0.0.5:7447 --run-id B-dvf-s0-t0 --web --grid B"])
    p.add_argument("run_dir", nargs="?", metavar="RUN_DIR",
                   help=f"the output directory of a dvf up run (default {DEFAULT_RUN_DIR} when no --connect is "
                        f"given); its pids.json also decides --mode and --connect")
    p.add_argument("--run-id", dest="run_id", help="the run to watch, e.g. B-dvf-s0-t0 (default: from RUN_DIR)")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: until Ctrl-C or the run "
                                                 "ends; with --web, until Ctrl-C or SIGTERM)")
    web = p.add_argument_group("the browser view (--web)")
    web.add_argument("--web", action="store_true",
                     help="serve the view as a page at http://127.0.0.1:PORT/ (a run that has ended: its replay)")
    web.add_argument("--port", type=int, default=WEB_PORT,
                     help=f"the page's TCP port on 127.0.0.1 (default {WEB_PORT}; 0: any free one, printed)")
    web.add_argument("--grid", help="the run's grid, name or file, for the drawing (default: from RUN_DIR, else "
                                    "the run id's first part)")
    web.add_argument("--learn-steps", dest="learn_steps", type=int,
                     help="the run's learning ticks, for its progress (default: from RUN_DIR, else 60000)")
    web.add_argument("--eval-steps", dest="eval_steps", type=int,
                     help="the run's evaluation ticks (default: from RUN_DIR, else 60000)")
    flags.add_transport(p, mode="client")
    p.set_defaults(func=cmd_watch, mode=None)  # None: what RUN_DIR's run needs, else client
