"""Deployment: the compose file, every service's command line, and a grid run through a router."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from dvf.cli import build_parser
from dvf.transport import free_tcp_endpoint
from orchestrator.compose import compose_yaml, service_commands
from orchestrator.config import ExperimentConfig, ProtocolConfig
from orchestrator.experiment import cost_sha256
from tests.test_distributed import ROOT, engine_run

DVF = [sys.executable, "-m", "dvf.cli"]


def test_dvf_compose_reproduces_the_checked_in_file():
    assert compose_yaml("B") == (ROOT / "docker-compose.yml").read_text()


def test_every_service_command_is_accepted_by_the_cli():
    from dvf import cli

    cmds = service_commands((ROOT / "docker-compose.yml").read_text())
    assert {"router", "orchestrator", "plant", "node-d0", "node-d3"} <= set(cmds)
    for name, argv in cmds.items():
        assert argv[0] == "dvf", name
        args = build_parser().parse_args(argv[1:])
        if args.command in ("orchestrator", "plant", "node"):
            cli._run_config(args)  # validates grid, algorithm, steps, run id


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed")
def test_the_compose_file_passes_docker_compose_config():
    p = subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr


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
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    summary = json.loads((tmp_path / "summary.json").read_text())
    cost, _ = engine_run("B", "dreward", ExperimentConfig(protocol=ProtocolConfig(learn_steps=900, eval_steps=300)))
    assert summary["runs"][0]["cost_series_sha256"] == cost_sha256(cost)
