"""Deployment: the compose file, every service's command line, and a grid run through a router."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from apps.cli import build_parser
from apps.compose import HEALTH_FILE, OVERRIDE_FILE, compose_yaml, router_override_yaml, service_commands
from dvf.config import ExperimentConfig, ProtocolConfig
from dvf.results import cost_sha256
from dvf.transport import free_tcp_endpoint
from tests.test_distributed import ROOT, engine_run

DVF = [sys.executable, "-m", "apps.cli"]


def stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM whatever still runs (a clean zenoh close), then SIGKILL what ignores it."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def test_dvf_compose_reproduces_the_checked_in_files():
    assert compose_yaml("B") == (ROOT / "docker-compose.yml").read_text()
    assert router_override_yaml() == (ROOT / OVERRIDE_FILE).read_text()


def test_every_service_command_is_accepted_by_the_cli():
    from apps import flags

    cmds = service_commands((ROOT / "docker-compose.yml").read_text())
    assert {"router", "orchestrator", "plant", "node-d0", "node-d3"} <= set(cmds)
    zenohd = cmds.pop("router")  # the official image's zenohd, with our router config mounted
    assert zenohd == ["-c", "/cfg/router.json5"] and (ROOT / "configs" / "zenoh" / "router.json5").exists()
    cmds["router"] = service_commands((ROOT / OVERRIDE_FILE).read_text())["router"]
    for name, argv in cmds.items():
        assert argv[0] == "dvf", name
        args = build_parser().parse_args(argv[1:])
        if args.command in ("orchestrator", "plant", "node"):
            flags.run_config(args)  # validates grid, algorithm, steps, run id
        assert args.health_file == HEALTH_FILE, name  # what the health check probes


def test_the_health_probe_follows_the_heartbeat(tmp_path):
    from dvf import health

    f = tmp_path / "beat"
    assert health.main([str(f)]) == 1  # not connected yet
    hb = health.Heartbeat(str(f))
    hb.beat(connected=False)
    assert not f.exists() and not hb.due()  # a disconnected process does not beat
    hb._next = 0.0
    assert hb.due()
    hb.beat(connected=True)
    assert health.main([str(f), "5"]) == 0
    old = f.stat().st_mtime - 60
    os.utime(f, (old, old))
    assert health.main([str(f), "5"]) == 1  # stale: stuck or cut off


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed")
def test_the_compose_files_pass_docker_compose_config():
    base = ["docker-compose", "-f", str(ROOT / "docker-compose.yml")]
    p = subprocess.run([*base, "config", "-q"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([*base, "-f", str(ROOT / OVERRIDE_FILE), "config"], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    router = p.stdout.split("\n  router:\n", 1)[1].split("\n  node-", 1)[0]
    assert "image: dvf:latest" in router and "- router" in router and "dvf.health" in router


@pytest.mark.timeout(240)
def test_a_grid_runs_through_a_router_as_clients(tmp_path):
    ep = free_tcp_endpoint()
    run = ["--grid", "B", "--algorithm", "dreward", "--learn-steps", "900", "--eval-steps", "300", "--run-id", "rt"]
    client = ["--mode", "client", "--connect", ep]
    procs = [subprocess.Popen([*DVF, "router", "--listen", ep], cwd=ROOT, stdout=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([*DVF, "orchestrator", *run, *client, "--out", str(tmp_path), "--quiet"],
                                      cwd=ROOT))
        procs.append(subprocess.Popen([*DVF, "plant", *run, *client], cwd=ROOT))
        procs += [subprocess.Popen([*DVF, "node", "--id", d, *run, *client], cwd=ROOT) for d in ("D0", "D1", "D2")]
        procs.append(subprocess.Popen([*DVF, "node", "--id", "D3", *run, *client], cwd=ROOT))
        assert procs[1].wait(timeout=200) == 0
        for p in procs[2:]:
            assert p.wait(timeout=30) == 0
    finally:
        stop_all(procs)
    summary = json.loads((tmp_path / "summary.json").read_text())
    cost, _ = engine_run("B", "dreward", ExperimentConfig(protocol=ProtocolConfig(learn_steps=900, eval_steps=300)))
    assert summary["runs"][0]["cost_series_sha256"] == cost_sha256(cost)


def _wait_port(endpoint: str, timeout: float = 20.0) -> None:
    import socket
    import time

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on {endpoint}")


def test_access_control_keeps_each_node_to_its_own_keys(tmp_path):
    import queue
    import time

    import zenoh

    ep = free_tcp_endpoint()
    p = subprocess.run([*DVF, "acl", "--grid", "B", "--out-dir", str(tmp_path), "--listen", ep, "--connect", ep],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    router = zenoh.open(zenoh.Config.from_file(str(tmp_path / "router.json5")))
    users = ("plant", "D0", "D1", "D2")
    sessions = {u: zenoh.open(zenoh.Config.from_file(str(tmp_path / f"{u}.json5"))) for u in users}
    got = {k: queue.SimpleQueue() for k in ("nb1", "obs1", "obs2", "req")}
    subs = [sessions["D0"].declare_subscriber("dvf/r/nb/D1", lambda s: got["nb1"].put(s.payload.to_bytes())),
            sessions["D1"].declare_subscriber("dvf/r/obs/D1", lambda s: got["obs1"].put(s.payload.to_bytes())),
            sessions["D1"].declare_subscriber("dvf/r/obs/D2", lambda s: got["obs2"].put(s.payload.to_bytes())),
            sessions["plant"].declare_subscriber("dvf/r/req/*", lambda s: got["req"].put(s.payload.to_bytes()))]
    try:
        deadline = time.monotonic() + 20
        while got["obs1"].empty() and time.monotonic() < deadline:  # until the allowed path works
            sessions["plant"].put("dvf/r/obs/D1", b"mine")
            time.sleep(0.05)
        for _ in range(5):
            sessions["D1"].put("dvf/r/nb/D1", b"real")
            sessions["D2"].put("dvf/r/nb/D1", b"forged")  # D2 posing as D1
            sessions["plant"].put("dvf/r/obs/D2", b"not yours")
            sessions["D1"].put("dvf/r/req/D1", b"real")
            sessions["D2"].put("dvf/r/req/D1", b"forged")
        time.sleep(0.5)  # let any leak arrive (nothing else can signal "no message")

        def drain(q):
            out = []
            while not q.empty():
                out.append(q.get())
            return out

        assert drain(got["nb1"]) == [b"real"] * 5
        assert drain(got["req"]) == [b"real"] * 5
        assert drain(got["obs2"]) == []
    finally:
        for s in subs:
            s.undeclare()
        for s in [*sessions.values(), router]:
            s.close()


@pytest.mark.timeout(240)
def test_a_grid_runs_through_a_router_with_access_control(tmp_path):
    ep = free_tcp_endpoint()
    cfg = tmp_path / "zenoh"
    assert subprocess.run([*DVF, "acl", "--grid", "B", "--out-dir", str(cfg), "--listen", ep, "--connect", ep],
                          capture_output=True, timeout=60, cwd=ROOT).returncode == 0
    run_grid_through_router(tmp_path, cfg, ep, "acl")


def run_grid_through_router(tmp_path, cfg, ep: str, run_id: str) -> None:
    """Grid B (dvf, 600 + 200 ticks) through `dvf router` with cfg/router.json5, every process a
    client with its own cfg/<user>.json5; asserts the engine's exact cost series."""
    run = ["--grid", "B", "--algorithm", "dvf", "--learn-steps", "600", "--eval-steps", "200", "--run-id", run_id]
    procs = [subprocess.Popen([*DVF, "router", "--zenoh-config", str(cfg / "router.json5")], cwd=ROOT,
                              stdout=subprocess.DEVNULL)]
    try:
        _wait_port(ep)  # a bare TCP connect (a TLS router only logs the failed handshake)
        as_client = lambda u: ["--mode", "client", "--zenoh-config", str(cfg / f"{u}.json5")]  # noqa: E731
        procs.append(subprocess.Popen([*DVF, "orchestrator", *run, *as_client("orchestrator"), "--out",
                                       str(tmp_path / "out"), "--quiet"], cwd=ROOT))
        procs.append(subprocess.Popen([*DVF, "plant", *run, *as_client("plant")], cwd=ROOT))
        for d in ("D0", "D1", "D2", "D3"):
            procs.append(subprocess.Popen([*DVF, "node", "--id", d, *run, *as_client(d)], cwd=ROOT))
        assert procs[1].wait(timeout=200) == 0
    finally:
        stop_all(procs)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    cost, _ = engine_run("B", "dvf", ExperimentConfig(protocol=ProtocolConfig(learn_steps=600, eval_steps=200)))
    assert summary["runs"][0]["cost_series_sha256"] == cost_sha256(cost)


@pytest.mark.parametrize("name", ["peer", "client", "router"])
def test_shipped_zenoh_configs_load(name):
    import zenoh

    conf = zenoh.Config.from_file(str(ROOT / "configs" / "zenoh" / f"{name}.json5"))
    assert name in conf.get_json("mode")


@pytest.mark.timeout(120)
def test_dvf_watch_shows_a_running_grid(tmp_path):
    import os
    import signal
    import time

    up = subprocess.Popen([*DVF, "up", "--grid", "B", "--learn-steps", "20000", "--eval-steps", "0", "--out",
                           str(tmp_path)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "events.jsonl").exists() or '"cost"' not in (tmp_path / "events.jsonl").read_text():
            assert time.monotonic() < deadline, "run did not start"
            time.sleep(0.1)
        orch = next(r for r in json.loads((tmp_path / "pids.json").read_text()) if r["role"] == "orchestrator")
        ep = orch["argv"][orch["argv"].index("--listen") + 1]
        p = subprocess.run([*DVF, "watch", "--run-id", "B-dvf-s0-t0", "--mode", "peer", "--connect", ep,
                            "--seconds", "3"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert p.returncode == 0, p.stderr
        last = p.stdout.strip().split("run B-dvf-s0-t0")[-1]
        assert "ticks/s" in last and "node/D2" in last and "plant/plant" in last and "V =" in last
    finally:
        os.killpg(up.pid, signal.SIGINT)
        try:
            up.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)
