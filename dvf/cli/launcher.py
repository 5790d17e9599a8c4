"""`dvf up`: start the orchestrator, the plant and one process per distributor on this machine."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dvf.errors import RunError, UsageError
from dvf.roles import flags
from dvf.signals import Stop, install_signal_handlers
from dvf.transport import free_tcp_endpoint, unix_endpoint
from plant.grid import Grid, load_grid

STOP_GRACE_S = 10.0  # s the processes get to end by themselves (saving their checkpoints) before SIGKILL
STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}
POLL_S = 0.1  # s between looks at the children


TOPOLOGIES = ("auto", "mesh", "router")
SHOWN_REASONS = 5  # causes a result may differ by that dvf up prints (all are in summary.json)
# How the processes of a local run link: unix-domain sockets (each process listens on its own socket
# file) cost less in the kernel than TCP on loopback, so a run ticks faster on less CPU
# (docs/performance.md). tcp: every process listens on 127.0.0.1.
LINKS = ("unix", "tcp")
DEFAULT_LINKS = "unix" if sys.platform.startswith("linux") else "tcp"
# chars of $TMPDIR beyond which the sockets go in /tmp: a socket's path must fit in 108 bytes, with
# "/dvf-" + 12 hex digits + "/node-D0-D15.sock" and the like after it
SOCKET_DIR_MAX_CHARS = 64
# auto: a peer mesh up to this many node processes, clients of one router beyond (docs/large-grids.md:
# an idle mesh's keep-alive traffic grows with the square of its processes, a router's linearly; a
# mesh of a few node groups is faster than their router, which handles every message twice).
MESH_MAX_NODE_PROCESSES = 16
# auto: one distributor per node process up to this many distributors, beyond that AUTO_NODES_PER_PROCESS.
AUTO_SOLO_MAX_DISTRIBUTORS = 16
AUTO_NODES_PER_PROCESS = 16


def topology_of(grid: str, topology: str, per_process: int = 0) -> str:
    """The topology to run: `auto` is mesh or router by the number of node processes."""
    if topology != "auto":
        return topology
    return "mesh" if len(grid_groups(load_grid(grid), per_process)) <= MESH_MAX_NODE_PROCESSES else "router"


def node_groups(distributors: list[str], per_process: int) -> list[list[str]]:
    """The distributors split, in the order given, into node processes of at most `per_process` each (0: auto)."""
    k = per_process or (1 if len(distributors) <= AUTO_SOLO_MAX_DISTRIBUTORS else AUTO_NODES_PER_PROCESS)
    return [distributors[i : i + k] for i in range(0, len(distributors), k)]


def grid_groups(g: Grid, per_process: int) -> list[list[str]]:
    """The node processes `dvf up` starts for a grid: node_groups in its depth-first order (neighbours together)."""
    return node_groups(list(g.depth_first), per_process)


def group_id(ds: list[str]) -> str:
    """A node process's id: its distributor, or its first and last (`D0-D13`) for a group."""
    return ds[0] if len(ds) == 1 else f"{ds[0]}-{ds[-1]}"


def dials(g: Grid, groups: list[list[str]], k: int) -> list[str]:
    """The processes node process k of a mesh connects to besides the orchestrator: the plant and earlier neighbours.

    The earlier neighbours are the node processes before it in `groups` that hold a neighbour of one of its
    distributors. Zenoh makes a link it learned by gossip once: should that link close (a lease lost under packet loss)
    while both ends keep their other links, it is never made again, and two live neighbours would go on
    without each other for the rest of the run. An endpoint a process connects to is dialled again when its
    link closes, so every link a tick needs is one that one of its ends connects to (docs/distributed.md).
    """
    owner = {d: group_id(ds) for ds in groups for d in ds}
    before = {owner[d] for ds in groups[:k] for d in ds}
    near = {owner[g.distributors[j]] for d in groups[k] for j in g.neighbours[g.node_index(d)]}
    return ["plant", *(group_id(ds) for ds in groups[:k] if group_id(ds) in near & before)]


def socket_dir(out_dir: Path) -> Path:
    """Where a local run's unix sockets live: short (a socket's path must fit in 108 bytes) and fixed by out_dir.

    Fixed, so that a process restarted from pids.json, or a resumed run, listens where its peers look.
    """
    tag = hashlib.sha256(str(out_dir.resolve()).encode()).hexdigest()[:12]
    tmp = Path(tempfile.gettempdir())
    return (tmp if len(str(tmp)) <= SOCKET_DIR_MAX_CHARS else Path("/tmp")) / f"dvf-{tag}"


def process_table(grid: str, common: list[str], out_dir: Path, endpoint: str | None = None, topology: str = "mesh",
                  per_process: int = 1, links: str = DEFAULT_LINKS) -> list[dict]:
    """[{role, id, argv}] of every process of a local run; any can be restarted by hand from argv.

    mesh: every process a peer, the orchestrator listening on `endpoint`; router: a `dvf router` on
    `endpoint` first, every process its client. A node process runs `per_process` distributors (0: auto).
    links "unix": every peer listens on a socket of its own in socket_dir(out_dir), and `endpoint`
    defaults to one there too; "tcp": each peer listens on a port of its own on 127.0.0.1, and
    `endpoint` defaults to a free one.
    """
    g = load_grid(grid)
    py = [sys.executable, "-m"]
    rows = []
    socks = socket_dir(out_dir) if links == "unix" else None
    if socks is not None:
        socks.mkdir(mode=0o700, exist_ok=True)
        endpoint = endpoint or unix_endpoint(socks / f"{'router' if topology == 'router' else 'orchestrator'}.sock")
    endpoint = endpoint or free_tcp_endpoint()
    if topology == "router":
        # The router knows the run's members, so that an observer linked to it cannot slow the run.
        run = ["--run-id", common[common.index("--run-id") + 1], "--grid", grid] if "--run-id" in common else []
        rows.append({"role": "router", "id": "router", "argv": [*py, "dvf", "router", "--listen", endpoint, *run]})
    hub = ["--mode", "client", "--connect", endpoint] if topology == "router" else ["--listen", endpoint]
    groups = grid_groups(g, per_process)
    # Where each peer listens, fixed before any starts, so that a node can connect to the plant and to its
    # neighbours (dials) and a process restarted from pids.json listens where its peers look.
    names = ["plant", *(f"node-{group_id(ds)}" for ds in groups)]
    listen: dict[str, str] = {}
    for n in names:
        ep = unix_endpoint(socks / f"{n}.sock") if socks is not None else free_tcp_endpoint()
        while ep in listen.values() or ep == endpoint:  # a port is free until it is taken: take each once
            ep = free_tcp_endpoint()
        listen[n] = ep

    def peer(name: str, connect: list[str] = ()) -> list[str]:
        """A process's link flags: a router's client, or a peer of the hub listening on its own socket or port."""
        if topology == "router":
            return hub
        return [a for ep in (endpoint, *connect) for a in ("--connect", ep)] + ["--listen", listen[name]]

    rows += [{"role": "orchestrator", "id": "orchestrator",
              "argv": [*py, "orchestrator", *common, *hub, "--out", str(out_dir)]},
             {"role": "plant", "id": "plant", "argv": [*py, "plant", *common, *peer("plant")]}]
    for k, ds in enumerate(groups):
        ident = group_id(ds)
        connect = [listen["plant" if d == "plant" else f"node-{d}"] for d in dials(g, groups, k)]
        rows.append({"role": "node", "id": ident, "argv": [*py, "node_agent", "--id", ",".join(ds), *common,
                                                           *peer(f"node-{ident}", connect)]})
    return rows


def up(grid: str, common: list[str], out_dir: Path, endpoint: str | None = None, topology: str = "mesh",
       per_process: int = 1, links: str = DEFAULT_LINKS, quiet: bool = False) -> int:
    """Run every process of one run until the orchestrator ends; returns its exit code."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("events.jsonl", "summary.json"):  # an earlier run's files in the same directory
        (out_dir / stale).unlink(missing_ok=True)
    rows = process_table(grid, common, out_dir, endpoint, topology, per_process, links)
    return _launch(quiet_rows(rows, quiet), out_dir)


def quiet_rows(rows: list[dict], quiet: bool) -> list[dict]:
    """The rows with the orchestrator's --quiet (no progress bar) set as this dvf up asks, whatever pids.json had."""
    for row in rows:
        if row["role"] == "orchestrator":
            row["argv"] = [a for a in row["argv"] if a != "--quiet"] + (["--quiet"] if quiet else [])
    return rows


def is_pids_table(rows) -> bool:
    """Whether parsed JSON has the shape dvf up writes to pids.json: rows with a role, an id and a command line."""
    return isinstance(rows, list) and bool(rows) and all(
        isinstance(r, dict) and {"role", "id", "argv"} <= set(r) and isinstance(r["role"], str)
        and isinstance(r["argv"], list) and r["argv"] and all(isinstance(a, str) for a in r["argv"]) for r in rows)


def resume(out_dir: Path, quiet: bool = False) -> int:
    """Start a stopped run again from DIR/pids.json; every process restores from its checkpoint."""
    try:
        rows = json.loads((out_dir / "pids.json").read_text())
        ok = is_pids_table(rows)
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise UsageError(f"{out_dir / 'pids.json'}: missing or not a pids.json written by dvf up; "
                         f"give the --out directory of an earlier run")
    roles = [r["role"] for r in rows]
    if roles.count("orchestrator") != 1 or roles.count("plant") != 1:
        raise UsageError(f"{out_dir / 'pids.json'}: it must have one orchestrator and one plant row, as dvf up "
                         f"writes it")
    return _launch(quiet_rows([{k: r[k] for k in ("role", "id", "argv")} for r in rows], quiet), out_dir)


def _spawn(rows: list[dict], logs: Path, procs: list[subprocess.Popen], files: list) -> None:
    """Start every row's process (the orchestrator on this terminal, the others into logs/)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for row in rows:
        # No stop may land between a child's start and its entry in procs (it would be orphaned).
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            out = sys.stdout
            if row["role"] != "orchestrator":
                out = (logs / f"{row['role']}-{row['id']}.log").open("a")
                files.append(out)
            # The child would inherit the blocked mask: it unblocks before it runs (dvf up has no other threads).
            p = subprocess.Popen(row["argv"], env=env, stdout=out, stderr=sys.stderr if out is sys.stdout else out,
                                 preexec_fn=_unblock_stop_signals)  # noqa: PLW1509
            row["pid"] = p.pid
            procs.append(p)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def _unblock_stop_signals() -> None:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def _launch(rows: list[dict], out_dir: Path) -> int:
    """Start the run's processes and watch them until the orchestrator ends, a child fails or a stop comes."""
    logs = out_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    files: list = []
    install_signal_handlers()  # SIGTERM, like Ctrl-C, stops every child before dvf up ends
    try:
        _spawn(rows, logs, procs, files)
        (out_dir / "pids.json").write_text(json.dumps(rows, indent=1))
        return _supervise(rows, procs, logs)
    except Stop:
        return 130
    finally:
        _stop(procs, grace=STOP_GRACE_S, term_first=True)  # nothing outlives dvf up, however it ends
        for f in files:
            f.close()


def _end_run(rows: list[dict], procs: list[subprocess.Popen], ended: subprocess.Popen) -> None:
    """The run is over: let its processes end by themselves, then stop the router (which never does)."""
    roles = [p for r, p in zip(rows, procs, strict=True) if r["role"] != "router" and p is not ended]
    _stop(roles, grace=STOP_GRACE_S)
    _stop([p for r, p in zip(rows, procs, strict=True) if r["role"] == "router"], grace=STOP_GRACE_S,
          term_first=True)


def _supervise(rows: list[dict], procs: list[subprocess.Popen], logs: Path) -> int:
    """Wait for the orchestrator's exit code; a child that fails ends the run at once, with its error line."""
    by_role = {r["role"]: p for r, p in zip(rows, procs, strict=True)}
    orchestrator, plant = by_role["orchestrator"], by_role["plant"]
    orchestrator_killed = False
    while True:
        code = orchestrator.poll()
        if code is not None and code < 0 and not orchestrator_killed and plant.poll() is None:
            # The orchestrator was killed, not finished: the run goes on without it until someone
            # starts it again (its argv is in pids.json); the plant ends when the run does.
            orchestrator_killed = True
            print(f"dvf up: the orchestrator was killed (signal {-code}); the run goes on: restart it with "
                  f"the argv in {logs.parent / 'pids.json'}", file=sys.stderr)
        if code is not None and not orchestrator_killed:
            if code != 0:
                _explain_unseen(rows, procs, logs)
            _end_run(rows, procs, orchestrator)
            return code
        if orchestrator_killed and plant.poll() is not None:
            _end_run(rows, procs, plant)
            return plant.returncode
        for row, p in zip(rows, procs, strict=True):
            # An error exit ends the run; a kill -9 (a negative code) is restarted by hand.
            if p is not orchestrator and p.poll() is not None and p.returncode > 0:
                line = last_line(logs / f"{row['role']}-{row['id']}.log")
                print(f"dvf up: {row['role']} {row['id']} failed (exit {p.returncode}): {line}", file=sys.stderr)
                _stop(procs, grace=STOP_GRACE_S, term_first=True)
                return 2
        time.sleep(POLL_S)


def _explain_unseen(rows: list[dict], procs: list[subprocess.Popen], logs: Path) -> None:
    """After a start timeout: what each process the orchestrator never saw is doing, as seen from here."""
    event = last_event(logs.parent / "events.jsonl", "start-timeout")
    unseen = set(event.get("unseen", [])) if event else set()
    for row, p in zip(rows, procs, strict=True):
        hit = sorted(members_of(row) & unseen)
        if not hit:
            continue
        state = (f"running (pid {p.pid}) but never linked to the orchestrator" if p.poll() is None
                 else f"not running (exit {p.returncode})")
        log = logs / f"{row['role']}-{row['id']}.log"
        print(f"dvf up: {', '.join(hit[:4])}{' ...' if len(hit) > 4 else ''}: {state}; {log} ends: {last_line(log)}",
              file=sys.stderr)


def members_of(row: dict) -> set[str]:
    """The processes ("role/id") a pids.json row runs: a node row's --id list, or its role and id."""
    if row["role"] == "node" and "--id" in row["argv"]:
        ids = row["argv"][row["argv"].index("--id") + 1]
        return {f"node/{d}" for d in ids.split(",")}
    return {f"{row['role']}/{row['id']}"}


def last_event(path: Path, event: str) -> dict | None:
    """The last record of `event` in the end of an events.jsonl (None if none or unreadable)."""
    for line in reversed(tail_lines(path, 262144)):
        if f'"{event}"' in line:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and rec.get("event") == event:
                return rec
    return None


def tail_lines(path: Path, n_bytes: int) -> list[str]:
    """The lines of a file's last n_bytes (none if it cannot be read)."""
    try:
        with path.open("rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - n_bytes))
            return f.read().decode(errors="replace").splitlines()
    except OSError:
        return []


def last_line(path: Path) -> str:
    """The last non-empty line of a log (what a failed process said last)."""
    lines = [x for x in tail_lines(path, 4096) if x.strip()]
    return lines[-1].strip() if lines else f"(nothing in {path})"


def _stop(procs: list[subprocess.Popen], grace: float, term_first: bool = False) -> None:
    """Let processes end by themselves (or SIGTERM them at once), then SIGTERM (clean close), then SIGKILL."""
    deadline = time.monotonic() + grace
    for sig in (signal.SIGTERM if term_first else None, signal.SIGTERM, signal.SIGKILL):
        for p in procs:
            if p.poll() is None and sig is not None:
                p.send_signal(sig)
        while time.monotonic() < deadline and any(p.poll() is None for p in procs):
            time.sleep(POLL_S)
        if all(p.poll() is not None for p in procs):
            return
        deadline = time.monotonic() + 3.0


def cmd_up(args: argparse.Namespace) -> int:
    """Every process of one distributed run on this machine, as Zenoh peers on loopback."""
    if args.resume is not None:
        code = resume(Path(args.resume), quiet=args.quiet)
        args.out = args.resume
    elif args.grid is None:  # argparse asks for one of them; this is for a caller of cmd_up
        raise UsageError("give --grid for a new run, or --resume DIR to continue a stopped one")
    else:
        code = _up_new(args)
    if code == 0:
        path = Path(args.out) / "summary.json"
        try:
            run = (summary := json.loads(path.read_text()))["runs"][0]
        except (OSError, ValueError, KeyError, IndexError, TypeError):
            raise RunError(f"the run ended without a readable {path}; see {Path(args.out) / 'events.jsonl'} and "
                           f"logs/, and continue it with dvf up --resume {args.out}") from None
        print(f"{run['grid']}/{run['algorithm']} trial {run['trial']}: eval avg cost {run['eval_avg_cost']}, "
              f"{summary.get('ticks_per_second')} ticks/s, cost_series_sha256 {run['cost_series_sha256'][:16]}...")
        differ = summary.get("may_differ_from_clean_run") or []
        for why in differ[:SHOWN_REASONS]:
            print(f"  may differ from a run without faults: {why}")
        if len(differ) > SHOWN_REASONS:
            print(f"  ... and {len(differ) - SHOWN_REASONS} more causes in {path}")
    return code


def _up_new(args: argparse.Namespace) -> int:
    rc = flags.run_config(args)
    args.run_id = rc.run_id
    if args.checkpoint_dir is None:
        # A fresh run: checkpoints of an earlier run in the same directory must not leak into it.
        ckpt = Path(args.out) / "checkpoints"
        shutil.rmtree(ckpt, ignore_errors=True)
        args.checkpoint_dir = str(ckpt)
    if args.nodes_per_process < 0:
        raise UsageError(f"--nodes-per-process {args.nodes_per_process}: give 0 (auto) or a positive count")
    return up(rc.grid_file, flags.common_argv(args), Path(args.out),
              topology=topology_of(rc.grid_file, args.topology, args.nodes_per_process),
              per_process=args.nodes_per_process, links=args.links, quiet=args.quiet)


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf up`."""
    p = flags.add_command(
        sub, "up", "a whole distributed run on this machine (one process per distributor)",
        "One distributed run on this machine: the orchestrator, the plant and one process per distributor "
        "(or per group of distributors), linked over Zenoh, until the run ends. It writes into --out: "
        "summary.json (the result), events.jsonl (every event), pids.json (each process's pid and command "
        "line, to restart one by hand or --resume the run), logs/ (each process's output) and checkpoints/.",
        ["dvf up --grid B --learn-steps 3000 --eval-steps 1000 --out runs/up",
         "dvf up --resume runs/up"])
    new_or_old = p.add_mutually_exclusive_group(required=True)
    new_or_old.add_argument("--grid", help=flags.GRID_HELP + " (a new run)")
    new_or_old.add_argument("--resume", metavar="DIR",
                            help="continue the stopped run in DIR (its pids.json and checkpoints)")
    flags.add_run(p, grid=False)
    flags.add_out(p, "DIR", "directory for summary.json, events.jsonl, pids.json, logs/ and checkpoints/ "
                  "(default runs/up)", default="runs/up")
    p.add_argument("--topology", default="auto", choices=TOPOLOGIES,
                   help=f"mesh: every process a Zenoh peer; router: a dvf router and its clients; auto: mesh up to "
                        f"{MESH_MAX_NODE_PROCESSES} node processes, router beyond (default auto)")
    p.add_argument("--links", default=DEFAULT_LINKS, choices=LINKS,
                   help=f"how the processes link: unix-domain sockets (in {tempfile.gettempdir()}/dvf-HASH) or TCP on "
                        f"127.0.0.1 (default {DEFAULT_LINKS})")
    p.add_argument("--nodes-per-process", type=int, default=0, metavar="K",
                   help=f"distributors per node process, sharing its session and thread; 0: auto (1 up to "
                        f"{AUTO_SOLO_MAX_DISTRIBUTORS} distributors, {AUTO_NODES_PER_PROCESS} beyond; default 0)")
    flags.add_quiet(p)
    p.set_defaults(func=cmd_up)
