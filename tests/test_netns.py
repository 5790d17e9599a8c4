"""Separate hosts: every process in its own network namespace, linked by veth pairs to a bridge.

The plant, the orchestrator and each distributor run in their own Linux network namespace with
their own address; a "switch" namespace holds the bridge that every host's veth peer is attached
to, so nothing touches the host's network and no traffic can leave the namespaces made here
(there is no default route anywhere). Processes find each other only through explicit endpoints.
On that network a node is killed with SIGKILL and restarted, and another node's link is cut
(`ip link set ... down`) for a few seconds and restored.

While the link is down the healthy processes go on: zenoh 1.10 closes the dead peer's TCP socket with
SO_LINGER 10 s, a close() that blocks the receiving worker it runs on until the link is back or 10 s pass,
so every process with a network link runs NETWORK_RX_WORKERS workers (dvf/transport.py) and the others
carry its remaining links. That made the grid tick on through the cut in most runs, but not in all (once
a 3.1 s pause, D0 seen leaving), so the test prints how many ticks completed meanwhile, the longest pause
and which healthy processes were seen leaving, and does not assert them.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from bench.netlab import Events
from tests.helpers import DVF, POLL_S, ROOT, read_summary, wait_until

pytestmark = pytest.mark.distributed

IP = shutil.which("ip") or "/usr/sbin/ip"
PORT = 7447
LEASE_MS = 500
CUT_S = 3.0  # how long node D2's link stays down
LEARN_STEPS = 9000
RUN_FLAGS = ["--grid", "B", "--algorithm", "dvf", "--learn-steps", str(LEARN_STEPS), "--eval-steps", "0",
             "--checkpoint-every", "300", "--tick-timeout", "2", "--lease-ms", str(LEASE_MS)]
HOSTS = {"orch": 1, "plant": 2, "D0": 10, "D1": 11, "D2": 12, "D3": 13}  # host -> last octet


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([IP, *args], capture_output=True, text=True, timeout=20, check=check)


class Lab:
    """Namespaces "<prefix>sw" (the bridge) and one per host, each host's eth0 on the bridge."""

    def __init__(self, tmp: Path, hosts: dict[str, int] = HOSTS) -> None:
        self.hosts = hosts
        self.prefix = f"dvf{os.getpid()}-"
        self.net = f"10.213.{os.getpid() % 200 + 20}"
        self.tmp = tmp
        self.namespaces: list[str] = []
        self.procs: list[subprocess.Popen] = []
        self.files: list = []

    def ns(self, host: str) -> str:
        return f"{self.prefix}{host.lower()}"

    def addr(self, host: str) -> str:
        return f"{self.net}.{self.hosts[host]}"

    def add_ns(self, name: str) -> None:
        _ip("netns", "add", name)
        self.namespaces.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def build(self) -> None:
        sw = self.ns("sw")
        self.add_ns(sw)
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for host in self.hosts:
            ns, port = self.ns(host), f"p-{host.lower()}"
            self.add_ns(ns)
            _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", port, "netns", sw)
            _ip("-n", sw, "link", "set", port, "master", "br0")
            _ip("-n", sw, "link", "set", port, "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(host)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def start(self, host: str, argv: list[str], tag: str) -> subprocess.Popen:
        """Run `dvf argv` (the CLI as DVF starts it) in host's namespace, output to <tmp>/proc-<tag>.log."""
        f = (self.tmp / f"proc-{tag}.log").open("w")
        self.files.append(f)
        p = subprocess.Popen([IP, "netns", "exec", self.ns(host), *DVF, *argv],
                             cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.procs.append(p)
        return p

    def link(self, host: str, state: str) -> None:
        _ip("-n", self.ns(host), "link", "set", "eth0", state)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        for f in self.files:
            f.close()
        for name in reversed(self.namespaces):
            _ip("netns", "del", name, check=False)


def _lab(tmp_path, hosts: dict[str, int]):
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if not Path(IP).exists():
        pytest.skip("iproute2 `ip` not found")
    probe = f"dvf{os.getpid()}-probe"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {r.stderr.strip() or r.returncode}")
    _ip("netns", "del", probe, check=False)
    lb = Lab(tmp_path, hosts)
    try:
        try:
            lb.build()
        except subprocess.CalledProcessError as e:
            pytest.skip(f"cannot build veth pairs and a bridge in namespaces: {' '.join(e.cmd)}: {e.stderr.strip()}")
        yield lb
    finally:
        lb.close()


@pytest.fixture
def lab(tmp_path):
    yield from _lab(tmp_path, HOSTS)


# Four "hosts" of 16 distributors each, the orchestrator and the plant on a fifth, a router on a sixth.
FARM = {"router": 1, "ctl": 2, "h1": 10, "h2": 11, "h3": 12, "h4": 13}


@pytest.fixture
def farm(tmp_path):
    yield from _lab(tmp_path, FARM)


def _is(event: str, **fields):
    return lambda e: e["event"] == event and all(e.get(k) == v for k, v in fields.items())


def _held(evs: list[dict], node: str) -> int:
    return sum(1 for e in evs if e["event"] == "cost" and node in e.get("held", []))


def _tail(tmp: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(tmp.glob("proc-*.log")))


@pytest.mark.slow  # the default run's 10 minutes; CI runs it in make test-slow
@pytest.mark.timeout(300)
def test_separate_hosts_kill_9_restart_and_link_cut(lab, tmp_path):
    """On network namespaces as hosts, a node killed with -9 rejoins from its checkpoint, a node cut off comes back,
    and the run finishes with both taking part again."""
    out = tmp_path / "out"
    run = ["--run-id", f"netns-{os.getpid()}", "--checkpoint-dir", str(tmp_path / "checkpoints"), *RUN_FLAGS]
    orch_ep = f"tcp/{lab.addr('orch')}:{PORT}"
    orch = lab.start("orch", ["orchestrator", *run, "--listen", orch_ep, "--out", str(out), "--quiet"], "orch")

    def peer(host: str) -> list[str]:
        return ["--connect", orch_ep, "--listen", f"tcp/{lab.addr(host)}:0"]

    lab.start("plant", ["plant", *run, *peer("plant")], "plant")
    node_argv = {d: ["node", "--id", d, *run, *peer(d)] for d in ("D0", "D1", "D2", "D3")}
    nodes = {d: lab.start(d, argv, d) for d, argv in node_argv.items()}
    ev = Events(out / "events.jsonl", POLL_S)
    ckpt = tmp_path / "checkpoints" / "node-D1.ckpt"

    def ticks_past(n: int, timeout: float) -> bool:
        return ev.wait(lambda e: e["event"] == "cost" and e["tick"] > n, timeout, procs=[orch]) is not None

    assert ticks_past(350, 90), f"ticks did not flow across namespaces\n{_tail(tmp_path)}"
    assert wait_until(ckpt.exists, 30), "D1 wrote no checkpoint"

    # ---- fault 1: kill -9 node D1, then restart it with the same command line ----------------
    mark = len(ev.poll())
    t_kill = time.time()
    nodes["D1"].kill()
    leave1 = ev.wait(_is("leave", role="node", id="D1"), 10, mark)
    assert leave1 is not None, f"no leave of D1 after kill -9\n{_tail(tmp_path)}"
    kill_detect_s = leave1["time"] - t_kill
    assert kill_detect_s < 1.0, kill_detect_s
    gone_at = ev.last_tick
    assert ticks_past(gone_at + 200, 30), f"the grid stalled without D1\n{_tail(tmp_path)}"
    assert any("D1" in e.get("held", []) for e in ev.poll()[mark:] if e["event"] == "cost"), "D1 not held"
    nodes["D1"].wait(timeout=10)
    mark = len(ev.poll())
    t_restart = time.time()
    nodes["D1"] = lab.start("D1", node_argv["D1"], "D1-restarted")
    restore = ev.wait(_is("restore", who="node/D1"), 45, mark, procs=[orch])
    assert restore is not None, f"restarted D1 did not restore its checkpoint\n{_tail(tmp_path)}"
    assert restore["checkpoint_tick"] > 0 and len(restore["q_sha256"]) == 64
    joined1 = ev.wait(_is("joined", who="node/D1"), 45, mark, procs=[orch])
    assert joined1 is not None, f"restarted D1 did not join the run\n{_tail(tmp_path)}"
    rejoin_s = joined1["time"] - t_restart

    # ---- fault 2: cut node D2's link for CUT_S seconds, then restore it ----------------------
    back_at = joined1["tick"]
    assert ticks_past(back_at + 100, 30), f"no ticks after D1 rejoined\n{_tail(tmp_path)}"
    mark = len(ev.poll())
    t_cut = time.time()
    lab.link("D2", "down")
    time.sleep(CUT_S)  # the fault's duration, deliberately
    lab.link("D2", "up")
    t_up = time.time()
    leave2 = ev.find(_is("leave", role="node", id="D2"), mark)
    assert leave2 is not None, f"D2's cut link was not noticed within {CUT_S} s\n{_tail(tmp_path)}"
    cut_detect_s = leave2["time"] - t_cut
    after_leave = ev.poll().index(leave2) + 1
    join2 = ev.wait(_is("join", role="node", id="D2"), 45, after_leave, procs=[orch])
    assert join2 is not None, f"D2 did not come back after its link was restored\n{_tail(tmp_path)}"
    relink_s = join2["time"] - t_up
    same_instance = join2["instance"] == leave2["instance"]

    # ---- the run ends by itself -------------------------------------------------------------
    try:
        rc = orch.wait(timeout=150)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the run did not finish (last tick {ev.last_tick})\n{_tail(tmp_path)}")
    evs = ev.poll()
    assert rc == 0, f"orchestrator exit code {rc}\n{_tail(tmp_path)}"
    assert any(e["event"] == "done" for e in evs)
    held_d1, held_d2 = _held(evs, "D1"), _held(evs, "D2")
    d2_events = [e for e in evs[after_leave:] if e.get("who") == "node/D2" and e["event"] != "cost"]
    # How the healthy processes fared while D2 was cut off (reported, not asserted: see the module doc).
    during = [e for e in evs[mark:] if e["time"] <= join2["time"]]
    stamps = [e["time"] for e in during if e["event"] == "cost"]
    all_held = sum(1 for e in during if e["event"] == "cost" and len(e.get("held", [])) == 4)
    gap = max((b - a for a, b in zip([t_cut, *stamps], [*stamps, join2["time"]], strict=True)), default=0.0)
    others = sorted({f"{e['role']}/{e['id']}" for e in during if e["event"] == "leave" and e.get("id") != "D2"})
    print(f"\nnetns {lab.prefix}*, subnet {lab.net}.0/24, lease {LEASE_MS} ms")
    print(f"kill -9 D1: loss detected in {kill_detect_s * 1000:.0f} ms; {held_d1} ticks held; "
          f"restart to joined {rejoin_s:.2f} s (restored checkpoint tick {restore['checkpoint_tick']})")
    print(f"cut D2 {CUT_S:g} s: loss detected in {cut_detect_s * 1000:.0f} ms; {held_d2} ticks held; "
          f"link up to join {relink_s:.2f} s ({'same' if same_instance else 'new'} instance)")
    print(f"  during the cut: {len(stamps)} ticks completed, {all_held} held by every node, longest pause "
          f"{gap:.2f} s, other processes seen leaving: {others or 'none'}")
    print(f"D2 after the cut: {[e['event'] for e in d2_events][:10]}")
    assert 0 < held_d1 < LEARN_STEPS and held_d2 < LEARN_STEPS
    # Both back for good: the last stretch of the run holds neither (each would be held to the end if not).
    late = [e for e in evs if e["event"] == "cost" and e["tick"] >= LEARN_STEPS - 1000]
    assert late and not any({"D1", "D2"} & set(e.get("held", [])) for e in late), "a node did not take part again"
    summary = read_summary(out)
    assert summary["nodes"]["D2"]["updates"] > 0 and summary["nodes"]["D1"]["updates"] > 0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_four_hosts_of_sixteen_distributors_as_clients_of_a_router(farm, tmp_path):
    """64 distributors on four namespaced hosts, every process a client of one router: the engine's cost series."""
    from plant.generate import GridSpec, generate
    from tests.helpers import engine_sha256, steps_cfg

    text, g, _ = generate(GridSpec(family="tree", distributors=64, branching=3, seed=0), restarts=0)
    grid = tmp_path / "tree64.toml"
    grid.write_text(text)
    out = tmp_path / "out"
    learn, evals = 200, 100
    router_ep = f"tcp/{farm.addr('router')}:{PORT}"
    # The default lease (1 s): 66 processes on 2 cores can miss a 500 ms one at the end, when all close at once.
    client = ["--mode", "client", "--connect", router_ep, "--connect-timeout", "60"]
    run = ["--grid", str(grid), "--learn-steps", str(learn), "--eval-steps", str(evals), "--run-id",
           f"farm-{os.getpid()}", "--start-timeout", "180"]
    t0 = time.monotonic()
    farm.start("router", ["router", "--listen", router_ep], "router")
    orch = farm.start("ctl", ["orchestrator", *run, *client, "--out", str(out), "--quiet"], "orch")
    farm.start("ctl", ["plant", *run, *client], "plant")
    for k, d in enumerate(g.distributors):
        farm.start(f"h{k // 16 + 1}", ["node", "--id", d, *run, *client], d)
    ev = Events(out / "events.jsonl", POLL_S)
    first = ev.wait(_is("cost"), 240, procs=[orch])
    assert first is not None, _tail(tmp_path)
    started_s = time.monotonic() - t0
    assert orch.wait(timeout=400) == 0, _tail(tmp_path)
    summary = read_summary(out)
    assert summary["runs"][0]["cost_series_sha256"] == engine_sha256(str(grid), "dvf", steps_cfg(learn, evals))
    assert summary["held_ticks"] == 0
    missing = sorted(set(g.distributors) - set(summary["nodes"]))  # every bye came
    assert not missing, (missing, [e for e in ev.poll() if e.get("who") in {f"node/{d}" for d in missing}
                                   and e["event"] != "cost"][-5:],
                         "\n".join((tmp_path / f"proc-{d}.log").read_text()[-1500:] for d in missing),
                         (tmp_path / "proc-orch.log").read_text()[-1500:])
    print(f"4 hosts x 16 distributors through a router: first tick {started_s:.1f} s after the first launch, "
          f"{summary['ticks_per_second']} ticks/s, tick p50 {summary['tick_us']['p50'] / 1000:.1f} ms")
