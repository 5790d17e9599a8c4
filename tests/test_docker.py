"""`docker-compose up` of grid B on images built here from a local Debian base (no registry).

Marked slow (CI runs them after `make test`): a clean run that must learn the engine's exact cost
series, and a run that survives a crashed node container (the restart policy brings it back with
its checkpoint), a `docker kill`ed one started again by hand, and one cut off its network.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from dvf.cli.compose import ROUTER_PORT, ZENOHD_IMAGE, compose_yaml
from dvf.engine.agents import run_agents
from plant.grid import load_grid
from tests.helpers import ROOT, engine_sha256, read_events, read_summary, steps_cfg

pytestmark = pytest.mark.slow


def _docker_ok() -> str | None:
    if shutil.which("docker") is None or shutil.which("docker-compose") is None:
        return "docker or docker-compose is not installed"
    if os.geteuid() != 0:
        return "needs root (docker socket, debootstrap)"
    if subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode != 0:
        return "the docker engine does not answer"
    return None


@pytest.fixture(scope="module")
def images() -> list[str] | None:
    """dvf:latest and zenohd's image built on the Debian base (both cached); the build's error line, if any."""
    why = _docker_ok()
    if why:
        pytest.skip(why)
    build = subprocess.run(["bash", str(ROOT / "deploy" / "build-images.sh")], capture_output=True, text=True,
                           timeout=2400, cwd=ROOT, env={**os.environ, "PY": str(ROOT / ".venv" / "bin" / "python")})
    print(build.stdout)  # what was built and how long zenohd took (pytest -s)
    if build.returncode != 0:
        if not _image("dvf-base:local"):  # the Debian mirror, not our code: say so and skip
            pytest.skip(f"could not build the Debian base image: {build.stderr.strip().splitlines()[-1:]}")
        if not _image("dvf:latest"):
            pytest.fail(f"building dvf:latest failed: {build.stderr[-2000:]}")
    return build.stderr.strip().splitlines()[-1:] if build.returncode else None


def _image(name: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", name], capture_output=True).returncode == 0


class Grid:
    """One compose project of grid B with its runs directory bind-mounted from the test's tmp dir."""

    def __init__(self, tmp: Path, learn: int, evals: int, every: int, router: str = "dvf",
                 agents: tuple[str, ...] = ()) -> None:
        self.runs = tmp / "runs"
        self.runs.mkdir()
        self.runs.chmod(0o777)  # the containers run as an unprivileged user
        text = compose_yaml("B", "dvf", learn, evals, router=router, checkpoint_every=every, agents=agents)
        text = text.replace("    - runs:/runs", f"    - {self.runs}:/runs")
        text = text.replace("./configs/zenoh/", f"{ROOT}/configs/zenoh/")  # the file is written elsewhere
        text = text.replace(f'    ports:\n      - "{ROUTER_PORT}"\n', "")  # no clash with a grid the user runs
        assert ROUTER_PORT not in text
        (tmp / "docker-compose.yml").write_text(text)
        self.project = f"dvftest{os.getpid()}{tmp.name[-6:].lower().replace('_', '')}"
        self.dc = ["docker-compose", "-f", str(tmp / "docker-compose.yml"), "-p", self.project]

    def compose(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run([*self.dc, *args], capture_output=True, text=True, timeout=timeout)

    def container(self, service: str) -> str:
        return f"{self.project}_{service}_1"

    def inspect(self, service: str, fmt: str) -> str:
        p = subprocess.run(["docker", "inspect", "-f", fmt, self.container(service)], capture_output=True,
                           text=True, timeout=30)
        return p.stdout.strip()

    def events(self) -> list[dict]:
        return read_events(self.runs / "B")

    def wait(self, cond, timeout: float, what: str):
        """Poll cond() (on events, container states) until truthy; fail naming `what` and the log tail."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = cond()
            if got:
                return got
            if self.inspect("orchestrator", "{{.State.Status}}") == "exited":
                got = cond()  # it may have exited between the two looks: what it left decides
                if got:
                    return got
                break
            time.sleep(0.5)
        tail = [f"{e.get('event')} {e.get('who', e.get('id'))} {e.get('tick', '')}" for e in self.events()[-15:]]
        state = self.inspect("orchestrator", "{{.State.Status}} exit={{.State.ExitCode}} restarts={{.RestartCount}}")
        pytest.fail(f"{what} (within {timeout:g} s); last events: {tail}; orchestrator {state}; logs:\n{self.logs()}")

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "20").stdout[-4000:]


def _first(events: list[dict], start: int = 0, **want) -> tuple[int, dict] | None:
    for i, e in enumerate(events[start:], start):
        if all(e.get(k) == v for k, v in want.items()):
            return i, e
    return None


@pytest.mark.timeout(900)
@pytest.mark.parametrize("router", ["zenohd", "dvf"])
def test_docker_compose_up_learns_grid_b_like_the_engine(images, tmp_path, router):
    """The default compose file (zenohd, built from crates.io) and its `dvf router` variant."""
    if router == "zenohd" and not _image(ZENOHD_IMAGE):
        pytest.skip(f"{ZENOHD_IMAGE} could not be built here: {images}")
    grid = Grid(tmp_path, 900, 300, 1000, router)
    try:
        up = grid.compose("up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "orchestrator",
                          timeout=400)
        assert up.returncode == 0, up.stdout[-3000:]
        summary = read_summary(grid.runs / "B")
        assert summary["runs"][0]["cost_series_sha256"] == engine_sha256("B", "dvf", steps_cfg(900, 300))
    finally:
        grid.compose("down", "-v", "--remove-orphans")


@pytest.mark.timeout(900)
def test_docker_compose_up_with_a_users_agent_on_one_node_gives_the_in_process_result(images, tmp_path):
    """`dvf compose --agent D3=examples/agents/sarsa.py:Sarsa`: the agent's file is the image's, and the mixed run's
    cost series is the one `dvf experiment --agent D3=...` gives."""
    name = "examples/agents/sarsa.py:Sarsa"  # relative: the image's working directory holds examples/
    grid = Grid(tmp_path, 900, 300, 1000, "dvf", agents=(f"D3={name}",))
    try:
        up = grid.compose("up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "orchestrator",
                          timeout=400)
        assert up.returncode == 0, up.stdout[-3000:]
        summary = read_summary(grid.runs / "B")
        assert summary["nodes"]["D3"]["agent"] == name and summary["agent_faults"] == []
        rec, _ = run_agents(load_grid("B"), steps_cfg(900, 300), 0,
                            lambda d: f"{ROOT}/{name}" if d == "D3" else "dvf", "x")
        assert summary["runs"][0]["cost_series_sha256"] == rec.cost_series_sha256
    finally:
        grid.compose("down", "-v", "--remove-orphans")


CUT_S = 4.0  # s; how long node D3's container stays off the network


@pytest.mark.timeout(900)
def test_compose_grid_survives_a_crashed_a_killed_and_a_cut_off_node(images, tmp_path):
    """A compose grid whose node is killed with -9 (restarted from its checkpoint), another docker-killed and started
    again, and a third cut off the network, finishes by itself with every node to the end."""
    learn, evals = 20000, 2000
    grid = Grid(tmp_path, learn, evals, 250)
    services = ["router", "orchestrator", "plant", "node-d0", "node-d1", "node-d2", "node-d3"]
    try:
        up = grid.compose("up", "-d", "--no-build")
        assert up.returncode == 0, up.stderr[-3000:]
        # Every container reports healthy: its process is connected and its loop turns.
        grid.wait(lambda: all(grid.inspect(s, "{{.State.Health.Status}}") == "healthy" for s in services), 150,
                  "not every container became healthy")

        # ---- a crash: SIGKILL the node's process tree from the host; the restart policy restarts it ----
        ckpt = grid.wait(lambda: _first(grid.events(), event="checkpoint", who="node/D1"), 120,
                         "node D1 wrote no checkpoint")
        pid = grid.inspect("node-d1", "{{.State.Pid}}")
        subprocess.run(["kill", "-9", pid], check=True)
        restore = grid.wait(lambda: _first(grid.events(), ckpt[0], event="restore", who="node/D1"), 60,
                            "the crashed node D1 was not restarted with its checkpoint")[1]
        assert int(grid.inspect("node-d1", "{{.RestartCount}}")) >= 1
        saved = [e for e in grid.events() if e["event"] == "checkpoint" and e["who"] == "node/D1"
                 and e["tick"] == restore["checkpoint_tick"]]
        assert saved, f"no checkpoint event at tick {restore['checkpoint_tick']}"
        assert restore["q_sha256"] == saved[-1]["q_sha256"]  # the restored table is the last checkpoint

        # ---- `docker kill` is a manual stop for docker (no restart); started again, the node restores ----
        mark = len(grid.events())
        assert subprocess.run(["docker", "kill", grid.container("node-d2")], capture_output=True).returncode == 0
        grid.wait(lambda: _first(grid.events(), mark, event="leave", role="node", id="D2"), 30,
                  "node D2's kill was not noticed")
        assert grid.compose("start", "node-d2").returncode == 0
        grid.wait(lambda: _first(grid.events(), mark, event="restore", who="node/D2"), 60,
                  "node D2 did not restore its checkpoint after `docker-compose start`")

        # ---- a cut: node D3 off the network for CUT_S seconds, then back ----
        mark = len(grid.events())
        net = f"{grid.project}_default"
        assert subprocess.run(["docker", "network", "disconnect", net, grid.container("node-d3")],
                              capture_output=True).returncode == 0
        time.sleep(CUT_S)  # the fault's duration, deliberately
        assert subprocess.run(["docker", "network", "connect", net, grid.container("node-d3")],
                              capture_output=True).returncode == 0
        leave = grid.wait(lambda: _first(grid.events(), mark, event="leave", role="node", id="D3"), 30,
                          "node D3's cut was not noticed")
        grid.wait(lambda: _first(grid.events(), leave[0], event="join", role="node", id="D3"), 60,
                  "node D3 did not come back after its network was reconnected")

        # ---- the run ends by itself, with every node learning to the end ----
        grid.wait(lambda: grid.inspect("orchestrator", "{{.State.Status}}") == "exited", 400,
                  "the run did not finish")
        assert grid.inspect("orchestrator", "{{.State.ExitCode}}") == "0", grid.logs()
        events = grid.events()
        assert any(e["event"] == "done" for e in events)
        summary = read_summary(grid.runs / "B")
        run = summary["runs"][0]
        assert math.isfinite(run["eval_avg_cost"])
        assert summary["held_ticks"] > 0  # ticks ran on without the nodes that were down
        byes = {e["who"] for e in events if e["event"] == "bye"}
        assert {"node/D0", "node/D1", "node/D2", "node/D3", "plant/plant"} <= byes
        print(f"compose faults: D1 restored at tick {restore['checkpoint_tick']}, eval cost "
              f"{run['eval_avg_cost']:.3f}, ticks held {summary['held_ticks']}, "
              f"{summary['ticks_per_second']} ticks/s")
    finally:
        grid.compose("down", "-v", "--remove-orphans")
