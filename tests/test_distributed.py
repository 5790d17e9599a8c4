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

from dvf.config import ExperimentConfig, ProtocolConfig, RunConfig
from dvf.results import cost_sha256
from dvf.service import Service
from dvf.transport import TransportConfig, free_tcp_endpoint
from engine.local import LocalEngine, RunSpec
from node_agent.service import Node
from orchestrator.service import Orchestrator
from plant.grid import load_grid
from plant.service import Plant

ROOT = Path(__file__).resolve().parents[1]
DVF = [sys.executable, "-m", "apps.cli"]


def engine_run(grid: str, algorithm: str, cfg: ExperimentConfig, trial: int = 0):
    e = LocalEngine(load_grid(grid), cfg, [RunSpec(algorithm, trial)])
    return e.run()[0], e


def node_table_sha(engine: LocalEngine, i: int) -> str:
    import hashlib

    lay = engine.agents.layout
    lo = lay.offset[i]
    return hashlib.sha256(engine.agents.q[0, lo : lo + lay.n_states[i] * lay.n_actions[i]].tobytes()).hexdigest()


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
    return json.loads((tmp_path / "summary.json").read_text())


@pytest.mark.timeout(300)
def test_in_process_peers_learn_exactly_what_the_engine_learns(tmp_path):
    cfg = ExperimentConfig(protocol=ProtocolConfig(learn_steps=450, eval_steps=150))
    summary = run_in_process(tmp_path, "B", "dvf", cfg)
    cost, engine = engine_run("B", "dvf", cfg)
    run = summary["runs"][0]
    assert run["cost_series_sha256"] == cost_sha256(cost)
    assert summary["held_ticks"] == 0 and not summary["bad_messages"]
    g = load_grid("B")
    for i, name in enumerate(g.distributors):
        assert summary["nodes"][name]["q_sha256"] == node_table_sha(engine, i)
    events = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    kinds = {e["event"] for e in events}
    assert {"run", "join", "ready", "phase", "cost", "bye", "done"} <= kinds
    assert sum(e["event"] == "cost" for e in events) == 600


def dvf_up(tmp_path: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([*DVF, "up", *args, "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.timeout(600)
@pytest.mark.parametrize("grid", ["B", "C"])
def test_dvf_up_equals_the_engine_for_every_algorithm(tmp_path, grid):
    if grid not in {p.stem for p in (ROOT / "configs" / "grids").glob("*.toml")}:
        pytest.skip(f"grid {grid} not shipped")
    cfg = ExperimentConfig(protocol=ProtocolConfig(learn_steps=1500, eval_steps=500))
    for alg in ("global", "local", "dreward", "dvf"):
        out = tmp_path / alg
        p = dvf_up(out, "--grid", grid, "--algorithm", alg, "--learn-steps", "1500", "--eval-steps", "500")
        assert p.returncode == 0, p.stderr[-2000:]
        summary = json.loads((out / "summary.json").read_text())
        cost, _ = engine_run(grid, alg, cfg)
        assert summary["runs"][0]["cost_series_sha256"] == cost_sha256(cost), alg
        assert summary["held_ticks"] == 0
        pids = json.loads((out / "pids.json").read_text())
        assert {r["role"] for r in pids} == {"orchestrator", "plant", "node"}
        assert all(r["argv"] and r["pid"] > 0 for r in pids)


def _wait_for(path: Path, cond, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and cond(path.read_text()):
            return True
        time.sleep(0.05)
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); read its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_every_process_cleanly(tmp_path, sig):
    p = subprocess.Popen([*DVF, "up", "--grid", "B", "--learn-steps", "100000", "--eval-steps", "0",
                          "--out", str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         start_new_session=True)
    try:
        assert _wait_for(tmp_path / "events.jsonl", lambda s: '"cost"' in s, 60), "run did not start"
        pids = [r["pid"] for r in json.loads((tmp_path / "pids.json").read_text())]
        os.killpg(p.pid, sig)  # as a terminal's Ctrl-C does: the whole process group
        p.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(_alive(x) for x in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [x for x in pids if _alive(x)], "processes left running"
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)


@pytest.mark.timeout(60)
def test_unreachable_peer_is_one_clear_line():
    ep = free_tcp_endpoint()
    p = subprocess.run([*DVF, "node", "--id", "D1", "--grid", "B", "--connect", ep, "--connect-timeout", "1"],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no zenoh peer answered" in lines[0] and ep in lines[0], p.stderr


@pytest.mark.timeout(60)
def test_unknown_node_id_is_one_clear_line():
    p = subprocess.run([*DVF, "node", "--id", "D9", "--grid", "B"], capture_output=True, text=True, timeout=30,
                       cwd=ROOT)
    assert p.returncode == 2 and "no distributor 'D9'" in p.stderr and len(p.stderr.strip().splitlines()) == 1
