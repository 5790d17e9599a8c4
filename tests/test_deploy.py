"""Deployment: the compose file, every service's command line, and a grid run through a router."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import time

import pytest
import zenoh

from dvf.cli.compose import HEALTH_FILE, OVERRIDE_FILE, compose_yaml, router_override_yaml, service_commands
from dvf.cli.main import build_parser
from dvf.transport import free_tcp_endpoint
from tests.helpers import (
    DVF,
    ROOT,
    engine_sha256,
    flag_value,
    last_tick,
    pid_of,
    read_summary,
    run_grid_through_router,
    start_up,
    steps_cfg,
    stop_all,
    stop_group,
    wait_until,
)


def test_dvf_compose_reproduces_the_checked_in_files():
    """The compose generator reproduces docker-compose.yml and the router override exactly as checked in."""
    assert compose_yaml("B") == (ROOT / "docker-compose.yml").read_text()
    assert router_override_yaml() == (ROOT / OVERRIDE_FILE).read_text()


def test_every_service_command_is_accepted_by_the_cli():
    """Every compose service's command parses with the CLI, its run config is valid, and it beats the probed file."""
    from dvf.roles import flags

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


def test_compose_with_an_agent_gives_every_service_the_same_run_and_a_bad_one_one_line(capsys):
    """--agent D3=FILE:Class reaches every service, whose run configs agree (the run id of RunConfig, the node's
    agent); the example's file is in the image; a distributor the grid lacks is one line, not a file."""
    from dvf.cli.main import main
    from dvf.roles import flags

    name = "examples/agents/sarsa.py:Sarsa"
    assert "COPY examples ./examples" in (ROOT / "Dockerfile").read_text()
    assert main(["compose", "--grid", "B", "--agent", f"D3={name}", "--on-agent-fault", "stop"]) == 0
    cmds = service_commands(capsys.readouterr().out)
    cmds.pop("router")
    configs = {}
    for svc, argv in cmds.items():
        assert argv[argv.index("--agent") + 1] == f"D3={name}", svc
        args = build_parser().parse_args(argv[1:])
        os.chdir(ROOT)  # the image's working directory holds examples/, as the checkout's root does
        configs[svc] = flags.run_config(args)
    assert len({rc.run_id for rc in configs.values()}) == 1
    rc = configs["node-d3"]
    assert rc.agent_of("D3") == name and rc.agent_of("D0") == "dvf" and rc.on_agent_fault == "stop"
    assert rc.run_id.startswith("B-agents-")
    assert main(["compose", "--grid", "B", "--agent", f"D9={name}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no distributor 'D9'" in err[0], err


def test_the_health_probe_follows_the_heartbeat(tmp_path):
    """The health probe passes only while a connected process's heartbeat is fresh; none yet, or a stale one, fails."""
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
    """docker-compose accepts both files; with the override the router runs from the dvf image with a health check."""
    base = ["docker-compose", "-f", str(ROOT / "docker-compose.yml")]
    p = subprocess.run([*base, "config", "-q"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([*base, "-f", str(ROOT / OVERRIDE_FILE), "config"], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    router = p.stdout.split("\n  router:\n", 1)[1].split("\n  node-", 1)[0]
    assert "image: dvf:latest" in router and "- router" in router and "dvf.health" in router


@pytest.mark.distributed
@pytest.mark.timeout(240)
def test_a_grid_runs_through_a_router_as_clients(tmp_path):
    """A grid whose processes are all clients of one dvf router finishes with the engine's exact cost series."""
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
    summary = read_summary(tmp_path)
    assert summary["runs"][0]["cost_series_sha256"] == engine_sha256("B", "dreward", steps_cfg(900, 300))


@pytest.mark.distributed
def test_access_control_keeps_each_node_to_its_own_keys(tmp_path):
    """Under the generated ACL no node can publish another's neighbour or request keys, nor read its observation."""
    ep = free_tcp_endpoint()
    p = subprocess.run([*DVF, "acl", "--grid", "B", "--out", str(tmp_path), "--listen", ep, "--connect", ep],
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


@pytest.mark.distributed
@pytest.mark.timeout(240)
def test_a_grid_runs_through_a_router_with_access_control(tmp_path):
    """A grid runs through a router that enforces the generated ACL and gives the engine's exact cost series."""
    ep = free_tcp_endpoint()
    cfg = tmp_path / "zenoh"
    assert subprocess.run([*DVF, "acl", "--grid", "B", "--out", str(cfg), "--listen", ep, "--connect", ep],
                          capture_output=True, timeout=60, cwd=ROOT).returncode == 0
    run_grid_through_router(tmp_path, cfg, ep, "acl")


@pytest.mark.parametrize("name", ["peer", "client", "router"])
def test_shipped_zenoh_configs_load(name):
    """Each Zenoh config in configs/zenoh loads in zenoh, in the mode its name says."""
    conf = zenoh.Config.from_file(str(ROOT / "configs" / "zenoh" / f"{name}.json5"))
    assert name in conf.get_json("mode")


@pytest.mark.distributed
@pytest.mark.timeout(120)
def test_dvf_watch_shows_a_running_grid(tmp_path):
    """dvf watch, joined to a running grid, shows its ticks/s, each node and the plant, and the value."""
    up = start_up(tmp_path, "--grid", "B", "--learn-steps", "20000", "--eval-steps", "0")
    try:
        assert wait_until(lambda: last_tick(tmp_path) >= 0, 60), "run did not start"
        ep = flag_value(pid_of(tmp_path, "orchestrator")["argv"], "--listen")
        p = subprocess.run([*DVF, "watch", "--run-id", "B-dvf-s0-t0", "--mode", "peer", "--connect", ep,
                            "--seconds", "3"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert p.returncode == 0, p.stderr
        last = p.stdout.strip().split("run B-dvf-s0-t0")[-1]
        assert "ticks/s" in last and "node/D2" in last and "plant/plant" in last and "V =" in last
    finally:
        stop_group(up, signal.SIGINT)
