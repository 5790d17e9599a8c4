"""The distributed runtime: in-process Zenoh peers, real processes, equivalence with the engine, shutdown."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dvf.cli import launcher
from dvf.config import ExperimentConfig, RunConfig
from dvf.results import cost_sha256
from dvf.session import Service
from dvf.transport import (
    NETWORK_RX_WORKERS,
    ONE_THREAD,
    ONE_WORKER,
    TransportConfig,
    free_tcp_endpoint,
    runtime_of,
    sending_inline,
)
from node_agent.service import Node
from orchestrator.service import Orchestrator
from plant.grid import load_grid
from plant.service import Plant
from tests.helpers import (
    DVF,
    ROOT,
    alive,
    dvf_up,
    engine_run,
    engine_sha256,
    flag_value,
    last_tick,
    node_table_sha,
    read_events,
    read_pids,
    read_summary,
    start_up,
    steps_cfg,
    stop_group,
    wait_until,
)

pytestmark = pytest.mark.distributed


def run_in_process(tmp_path: Path, grid: str, algorithm: str, cfg: ExperimentConfig) -> dict:
    """Every role in its own thread with its own zenoh session, meshed on loopback."""
    ep = free_tcp_endpoint()
    rc = RunConfig.of(load_grid(grid), algorithm, 0, cfg, f"t-{algorithm}", tick_timeout_s=20.0, start_timeout_s=30.0)
    listen = TransportConfig(listen=(ep,))
    peer = TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,))
    errors: list[BaseException] = []

    def role(fn):
        def target():
            try:
                fn()
            except BaseException as e:  # noqa: BLE001 - reported by the test
                errors.append(e)

        return threading.Thread(target=target, daemon=True)

    def orch():
        with Service(listen, rc.run_id, "orchestrator", "orchestrator") as svc:
            Orchestrator(svc, rc, tmp_path, progress=False).run()

    def plant():
        with Service(peer, rc.run_id, "plant", "plant") as svc:
            Plant(svc, rc).run()

    def node(name):
        def f():
            with Service(peer, rc.run_id, "node", name) as svc:
                Node(svc, rc, name).run()

        return f

    threads = [role(orch)]
    threads[0].start()
    time.sleep(0)  # the orchestrator listens first; the others retry connecting until it does
    rest = [role(plant)] + [role(node(n)) for n in load_grid(grid).distributors]
    for t in rest:
        t.start()
    for t in threads + rest:
        t.join(timeout=240)
        assert not t.is_alive(), "a role did not finish"
    assert not errors, errors
    return read_summary(tmp_path)


@pytest.mark.timeout(300)
def test_in_process_peers_learn_exactly_what_the_engine_learns(tmp_path):
    """Every role as an in-process zenoh peer learns the engine's exact cost series and Q tables, holding no tick."""
    cfg = steps_cfg(450, 150)
    summary = run_in_process(tmp_path, "B", "dvf", cfg)
    cost, engine = engine_run("B", "dvf", cfg)
    run = summary["runs"][0]
    assert run["cost_series_sha256"] == cost_sha256(cost)
    assert summary["held_ticks"] == 0 and not summary["bad_messages"]
    g = load_grid("B")
    for i, name in enumerate(g.distributors):
        assert summary["nodes"][name]["q_sha256"] == node_table_sha(engine, i)
    events = read_events(tmp_path)
    kinds = {e["event"] for e in events}
    assert {"run", "join", "ready", "phase", "cost", "bye", "done"} <= kinds
    assert sum(e["event"] == "cost" for e in events) == 600


@pytest.mark.timeout(600)
@pytest.mark.parametrize("grid", ["B", pytest.param("C", marks=pytest.mark.slow)])  # C: a minute; CI runs it
def test_dvf_up_equals_the_engine_for_every_algorithm(tmp_path, grid):
    """dvf up on grids B and C gives the engine's exact cost series for every algorithm and lists its processes."""
    cfg = steps_cfg(1500, 500)
    for alg in ("global", "local", "dreward", "dvf"):
        out = tmp_path / alg
        p = dvf_up(out, "--grid", grid, "--algorithm", alg, "--learn-steps", "1500", "--eval-steps", "500")
        assert p.returncode == 0, p.stderr[-2000:]
        summary = read_summary(out)
        assert summary["runs"][0]["cost_series_sha256"] == engine_sha256(grid, alg, cfg), alg
        assert summary["held_ticks"] == 0
        pids = read_pids(out)
        assert {r["role"] for r in pids} == {"orchestrator", "plant", "node"}
        assert all(r["argv"] and r["pid"] > 0 for r in pids)


def test_a_local_run_links_over_unix_sockets_of_its_own_or_tcp_ports(tmp_path, monkeypatch):
    """A local run links to its hub over unix sockets in a directory of its own (short under a long $TMPDIR), or TCP."""
    common = ["--grid", "B"]
    socks = launcher.socket_dir(tmp_path / "out")
    for topology in ("mesh", "router"):
        rows = launcher.process_table("B", common, tmp_path / "out", topology=topology, links="unix")
        listens = [flag_value(r["argv"], "--listen") for r in rows if "--listen" in r["argv"]]
        assert len(listens) == (1 if topology == "router" else len(rows))  # a router's clients listen nowhere
        assert len(set(listens)) == len(listens)
        for ep in listens:
            path = Path(ep.removeprefix("unixsock-stream/"))
            assert ep.startswith("unixsock-stream/") and path.parent == socks and len(str(path)) < 108, ep
        hub = next(r for r in rows if r["role"] == topology.replace("mesh", "orchestrator"))
        assert all(flag_value(r["argv"], "--connect") == flag_value(hub["argv"], "--listen")
                   for r in rows if r is not hub)
    assert launcher.socket_dir(tmp_path / "out") == socks != launcher.socket_dir(tmp_path / "other")
    monkeypatch.setattr("tempfile.tempdir", "/tmp/" + "x" * launcher.SOCKET_DIR_MAX_CHARS)  # a long $TMPDIR
    assert launcher.socket_dir(tmp_path / "out") == Path("/tmp") / socks.name
    rows = launcher.process_table("B", common, tmp_path / "out", links="tcp")
    assert all(flag_value(r["argv"], f).startswith("tcp/127.0.0.1:") for r in rows for f in ("--listen", "--connect")
               if f in r["argv"])


def test_a_session_listening_on_a_unix_socket_makes_its_directory_if_it_is_gone(tmp_path):
    """A process restarted from pids.json after /tmp was cleaned (a reboot) still listens where its peers look."""
    from dvf.transport import open_session

    sock = tmp_path / "gone" / "dvf-0123" / "node-D0.sock"
    session = open_session(TransportConfig(listen=(f"unixsock-stream/{sock}",)))
    try:
        assert sock.exists() and sock.parent.stat().st_mode & 0o777 == 0o700
    finally:
        session.close()


@pytest.mark.timeout(300)
@pytest.mark.parametrize("how", [("--links", "tcp"), ("--links", "unix", "--topology", "router")])
def test_dvf_up_equals_the_engine_over_either_links(tmp_path, how):
    """dvf up over TCP, or over unix sockets through a router, gives the engine's exact cost series."""
    p = dvf_up(tmp_path, "--grid", "B", "--learn-steps", "1500", "--eval-steps", "500", *how)
    assert p.returncode == 0, p.stderr[-2000:]
    assert read_summary(tmp_path)["runs"][0]["cost_series_sha256"] == engine_sha256("B", "dvf", steps_cfg(1500, 500))
    argv = " ".join(a for r in read_pids(tmp_path) for a in r["argv"])
    assert ("unixsock-stream/" in argv) == ("unix" in how) and ("tcp/" in argv) == ("tcp" in how)


@pytest.mark.timeout(300)
def test_a_run_with_numbas_cache_empty_holds_no_tick(tmp_path):
    """A run whose numba cache starts empty holds no tick and gives the engine's exact cost series."""
    # The plant's ticks run in zenoh's receiving thread: a first compile there (seconds) would stall its
    # session's leases, and every node's link to it with them. It compiles before its token instead.
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    p = subprocess.run([*DVF, "up", "--grid", "B", "--algorithm", "global", "--learn-steps", "300",
                        "--eval-steps", "100", "--out", str(tmp_path / "run")], capture_output=True, text=True,
                       timeout=240, cwd=ROOT, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert any((tmp_path / "numba-cache").iterdir())  # it did compile, into the empty cache
    summary = read_summary(tmp_path / "run")
    assert summary["held_ticks"] == 0
    assert summary["runs"][0]["cost_series_sha256"] == engine_sha256("B", "global", steps_cfg(300, 100))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_every_process_cleanly(tmp_path, sig):
    """SIGINT or SIGTERM to dvf up's process group stops every process of the run."""
    p = start_up(tmp_path, "--grid", "B", "--learn-steps", "100000", "--eval-steps", "0")
    try:
        assert wait_until(lambda: last_tick(tmp_path) >= 0, 60), "run did not start"
        pids = [r["pid"] for r in read_pids(tmp_path)]
        os.killpg(p.pid, sig)  # as a terminal's Ctrl-C does: the whole process group
        p.wait(timeout=30)
        wait_until(lambda: not any(alive(x) for x in pids), 15)
        assert not [x for x in pids if alive(x)], "processes left running"
    finally:
        stop_group(p)


@pytest.mark.timeout(60)
def test_unreachable_peer_is_one_clear_line():
    """A node that no peer answers exits 2 with one line naming the endpoint."""
    ep = free_tcp_endpoint()
    p = subprocess.run([*DVF, "node", "--id", "D1", "--grid", "B", "--connect", ep, "--connect-timeout", "1"],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no zenoh peer answered" in lines[0] and ep in lines[0], p.stderr


@pytest.mark.timeout(60)
def test_unknown_node_id_is_one_clear_line():
    """A node started with an id that is no distributor of the grid exits 2 with one line saying so."""
    p = subprocess.run([*DVF, "node", "--id", "D9", "--grid", "B"], capture_output=True, text=True, timeout=30,
                       cwd=ROOT)
    assert p.returncode == 2 and "no distributor 'D9'" in p.stderr and len(p.stderr.strip().splitlines()) == 1


# Run in a fresh interpreter: zenoh reads $ZENOH_RUNTIME once, when its first runtime starts.
THREADS_OF_A_SESSION = """
import json, os, sys, time
from dvf.transport import TransportConfig, free_tcp_endpoint, open_session
kw = json.loads(sys.argv[1])
ep = free_tcp_endpoint()
a = open_session(TransportConfig(listen=(ep,), **kw))
b = open_session(TransportConfig(connect=(ep,), **kw))  # a link accepted by one, made by the other
got = []
sub = a.declare_subscriber("threads/x", lambda s: got.append(1))
pub = b.declare_publisher("threads/x")
deadline = time.monotonic() + 10
while len(got) < 10 and time.monotonic() < deadline:  # until samples flow (the subscription is known to b)
    pub.put(b"x")
    time.sleep(0.01)
print(json.dumps(sorted(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))))
b.close()
a.close()  # which ends the thread that runs the subscriber's callback
"""


def session_threads(env_runtime: str | None, **tc) -> set[str]:
    """The runtime names ("rx", "acc", ...) of the Zenoh threads of a process with two linked sessions."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if env_runtime is not None:
        env["ZENOH_RUNTIME"] = env_runtime
    p = subprocess.run([sys.executable, "-c", THREADS_OF_A_SESSION, json.dumps(tc)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    names = json.loads(p.stdout.strip().splitlines()[-1])
    return {n.rsplit("-", 1)[0] for n in names if "-" in n}


def test_inline_steps_take_each_message_in_zenohs_thread_and_timeouts_and_joins_in_their_own():
    """drive(inline=True), as a lone node runs: a sample resumes the steps in the thread it arrives on.

    A wait that runs out resumes them in the driving thread. A peer's liveliness change is never
    handled inside zenoh's callback for it (a reaction there could come before that link's
    subscriptions are known): the driving thread takes it, or the next sample's thread does.
    """
    from dvf import wire
    from dvf.steps import drive

    ep, main = free_tcp_endpoint(), threading.current_thread()
    handled, joins, timeouts = [], [], []
    with Service(TransportConfig(listen=(ep,)), "inl", "node", "D0") as a, \
            Service(TransportConfig(connect=(ep,)), "inl", "orchestrator", "orchestrator") as b:
        a.route(a.keys.ctl, wire.Control, "orchestrator", lambda m, key: handled.append(threading.current_thread()))
        def in_token_callback() -> bool:
            f = sys._getframe()
            while f is not None and f.f_code.co_name != "_on_token":
                f = f.f_back
            return f is not None

        a.watch_members(lambda c: joins.append((c.role, in_token_callback())))

        def steps():
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.1:  # no message yet: only the waits' ends resume it
                timeouts.append(threading.current_thread())
                yield 0.01
            go.set()
            while len(handled) < 5 or not joins:
                yield 0.5
            return "done"

        stop, go = threading.Event(), threading.Event()

        def send():  # until the steps have had five (the first may come before a's subscription is known)
            go.wait(10)
            b.announce()  # a join that comes while the steps run inline
            while not stop.is_set():
                b.put(b.keys.ctl, wire.Control("inl", 0, "orchestrator", cmd="grant", until=1, expected=()))
                time.sleep(0.01)

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        try:
            assert drive(steps(), a, inline=True) == "done"
        finally:
            stop.set()
            sender.join(5)
    assert len(timeouts) >= 5 and all(t is main for t in timeouts)
    assert len(handled) >= 5 and all(t is not main for t in handled)  # zenoh's receiving thread
    assert ("orchestrator", False) in joins and not any(inside for _, inside in joins)  # never in the token's callback


# A callback of our own beside a service's subscription: both run on zenoh's one receiving thread.
STATE_OF_A_CALLBACK_THREAD = """
import json, threading, time
import zenoh
from dvf.session import Service
from dvf.transport import TransportConfig, free_tcp_endpoint
ep = free_tcp_endpoint()
mine, seen = threading.local(), []

def count(sample):
    mine.n = getattr(mine, "n", 0) + 1  # a threading.local lasts as long as the Python thread state
    seen.append(mine.n)

with Service(TransportConfig(listen=(ep,)), "t", "a", "a") as a, \\
        Service(TransportConfig(connect=(ep,)), "t", "b", "b") as b:
    a.subscribe("t/x", "x")
    sub = a.session.declare_subscriber("t/x", zenoh.handlers.Callback(count, indirect=False))
    deadline = time.monotonic() + 10
    while len(seen) < 20 and time.monotonic() < deadline:
        b.session.put("t/x", b"x")
        time.sleep(0.01)
    sub.undeclare()
print(json.dumps(seen))
"""


def test_a_zenoh_thread_keeps_its_python_thread_state_from_one_sample_to_the_next():
    """Zenoh's receiving thread keeps one Python thread state across samples: a threading.local counts on."""
    p = subprocess.run([sys.executable, "-c", STATE_OF_A_CALLBACK_THREAD], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    seen = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(seen) >= 20
    # A fresh state per sample would count 1 every time; the thread's one state counts on from its first.
    assert seen[-1] - seen[0] == len(seen) - 1, seen


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names from /proc")
def test_a_process_runs_zenoh_on_one_worker_and_a_sender_unless_told_otherwise():
    """Zenoh runs on one worker and a sender, an inline process's on the worker alone, unless told otherwise."""
    assert session_threads(None) == {"rx", "tx"}  # accepting, connecting and the app's tasks handed to rx
    # An inline process's (the plant, a lone node): sending there too, unless another runtime was chosen.
    assert session_threads(None, zenoh_runtime=sending_inline(TransportConfig()).zenoh_runtime) == {"rx"}
    assert sending_inline(TransportConfig(zenoh_runtime=None)).zenoh_runtime is None
    assert {"acc", "net", "app"} <= session_threads(None, zenoh_runtime=None)  # zenoh's own default
    assert {"acc", "net", "app"} <= session_threads("(rx: (worker_threads: 2))")  # the user's setting decides


def test_a_process_with_a_network_link_gets_a_second_receiving_worker():
    """A TCP link's close can block its worker for 10 s (SO_LINGER): with a network link, two receiving workers."""
    unix, tcp = "unixsock-stream//tmp/x/a.sock", "tcp/10.0.0.1:7447"
    assert runtime_of(TransportConfig(listen=(unix,), connect=(unix,))) == ONE_WORKER
    assert runtime_of(TransportConfig()) == ONE_WORKER
    for tc in (TransportConfig(listen=(unix,), connect=(tcp,)), TransportConfig(config_file="tls.json5")):
        wider = f"worker_threads: {NETWORK_RX_WORKERS}"
        assert runtime_of(tc) == ONE_WORKER.replace("worker_threads: 1", wider)
        assert runtime_of(sending_inline(tc)) == ONE_THREAD.replace("worker_threads: 1", wider)
    assert runtime_of(TransportConfig(connect=(tcp,), zenoh_runtime=None)) is None  # zenoh's own, as asked


@pytest.mark.timeout(120)
def test_the_message_floor_runs_every_tick_alone_and_in_a_group():
    """bench/floor.py, whose processes take dvf's receive path (the plant and a lone node inline), gets
    through every tick, one or two nodes per process, and prints its figures."""
    p = subprocess.run([sys.executable, "bench/floor.py", "--grid", "B", "--ticks", "300", "--nodes-per-process",
                        "1,2", "--no-real"], capture_output=True, text=True, timeout=100, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in p.stdout.splitlines() if "message floor" in ln]
    assert [ln.split(",")[1].strip() for ln in lines] == ["1 per node process", "2 per node process"]
    assert all(float(ln.split("(no computation): ")[1].split()[0]) > 0 for ln in lines)


@pytest.mark.timeout(120)
def test_the_own_work_breakdown_finds_each_part_on_the_ticks_path():
    """bench/own_work.py --breakdown finds each part of a tick on its path: five nonzero shares, about 100 % in all."""
    # bench/own_work.py --breakdown names the functions that make each part of a tick; one no longer on
    # the path (renamed, or bypassed) would read as 0 % and pass its time to "the rest" unseen.
    p = subprocess.run([sys.executable, "bench/own_work.py", "--breakdown", "--ticks", "300"],
                       capture_output=True, text=True, timeout=100, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    assert [ln.split(",")[1].strip() for ln in lines] == ["node D1", "the plant"]
    for ln in lines:
        shares = [float(part.rsplit(" ", 2)[-2]) for part in ln.split("cProfile: ")[1].split("; ")]
        assert len(shares) == 5 and all(v > 0 for v in shares) and 98 <= sum(shares) <= 102, ln
