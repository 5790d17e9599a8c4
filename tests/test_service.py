"""The role skeleton: the Zenoh session wrapper (dvf.session) and the role life cycle (dvf.lifecycle): byes
said until heard, a second instance of a process refused, a close that blocks, a process that ends when done."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from dvf import wire
from dvf.config import RunConfig
from dvf.errors import RunError
from dvf.lifecycle import Role
from dvf.session import Service
from dvf.transport import free_tcp_endpoint
from orchestrator.service import Orchestrator
from tests.helpers import (
    ROOT,
    engine_sha256,
    flag_value,
    offline,
    pid_of,
    read_summary,
    run_config,
    start_up,
    started,
    steps_cfg,
    stop_group,
)


class _Byer(Role):
    """A role with no work: it only says bye (counted), so its steps after the bye can be driven by hand."""

    ROLE = "node"

    def __init__(self, svc: Service, rc: RunConfig) -> None:
        super().__init__(svc, rc, "D0", "node-D0")
        self.byes = 0

    def start(self) -> bool:
        return True

    def ticks(self) -> None:
        return None

    def stop(self) -> int:
        self.byes += 1
        return 0


def test_a_process_says_bye_again_until_a_stop_no_longer_names_it(monkeypatch):
    """A bye lost at the session's close is said again: a process stays until the orchestrator has it."""
    monkeypatch.setattr("dvf.lifecycle.BYE_AGAIN_S", 0.0)
    rc = run_config()
    role = _Byer(offline("node", "D0", rc), rc)
    orch_token = role.keys.alive("orchestrator", "orchestrator", "0" * 24)
    role.svc.members.update(orch_token, False)

    def stop(*owed: str) -> None:
        role.on_control(wire.Control(rc.run_id, 0, "orchestrator", cmd="stop", until=120, expected=owed))

    steps = role.steps()
    assert next(steps) > 0 and role.byes == 1  # bye said, waiting to hear that it came
    assert steps.send(None) > 0 and role.byes == 1  # no stop yet: no second bye
    stop("node/D3", "node/D0")  # the orchestrator still misses this bye
    assert steps.send(None) > 0 and role.byes == 2
    stop("node/D3")  # it has it now
    with pytest.raises(StopIteration) as end:
        steps.send(None)
    assert end.value.value == 0 and role.byes == 2

    gone = _Byer(offline("node", "D0", rc), rc)  # no orchestrator token: nobody to wait for
    with pytest.raises(StopIteration):
        next(gone.steps())
    assert gone.byes == 1


def test_the_orchestrator_stops_again_naming_whoever_still_owes_a_bye(tmp_path, monkeypatch):
    """Each stop names the processes whose bye is missing, until all are in (the last one follows the summary)."""
    rc = run_config()
    orch = Orchestrator(offline("orchestrator", "orchestrator", rc), rc, tmp_path, progress=False)
    stops: list[tuple[str, ...]] = []
    arrivals = [["plant/plant", "node/D0", "node/D1"], [], ["node/D2", "node/D3"]]  # one wait brings none

    def wait(ready, timeout_s):
        for who in arrivals.pop(0) if arrivals else []:
            orch.byes[who] = {}
        return ready()

    monkeypatch.setattr(orch, "_ctl", lambda cmd, until, epoch=0, expected=None: stops.append((cmd, expected)))
    monkeypatch.setattr(orch, "wait", wait)
    for who in orch.need:  # every token is seen
        orch.svc.members.update(orch.keys.alive(*who.split("/"), "0" * 24), False)
    try:
        orch._collect_byes(120)
    finally:
        orch.events.close()
    everyone = tuple(sorted(orch.need))
    assert stops == [("stop", everyone), ("stop", ("node/D2", "node/D3")), ("stop", ("node/D2", "node/D3"))]


def test_an_older_live_instance_of_the_same_process_is_detected(monkeypatch):
    """A newcomer sees its older twin and refuses after the grace; the older one goes on."""
    rc = run_config()
    svc = offline("node", "D0", rc)
    role = Role(svc, rc, "D0", "node-D0")
    role.ROLE = "node"
    older, newer = "0" * 24, "f" * 24
    assert older < svc.instance < newer, "instance ids sort by start time"
    svc.members.update(svc.keys.alive("node", "D0", newer), False)
    assert not role.duplicate(), "a newer twin is its problem, not ours"
    svc.members.update(svc.keys.alive("node", "D0", older), False)
    assert role.duplicate(), "within the grace (a restart after kill -9) it waits"
    monkeypatch.setattr("dvf.lifecycle.DUPLICATE_GRACE_S", 0.0)
    time.sleep(0.01)
    with pytest.raises(RunError, match="node D0 already runs in run B-dvf-s0-t0"):
        role.duplicate()
    svc.members.update(svc.keys.alive("node", "D0", older), True)
    assert not role.duplicate(), "the twin went: carry on"


def test_a_session_close_that_blocks_does_not_keep_the_process(monkeypatch, capsys):
    """A role that has done its work ends even if zenoh's close blocks: the close has a deadline."""
    release = threading.Event()

    class StuckSession:
        def close(self) -> None:
            release.wait(60)

    svc = offline("orchestrator", "orchestrator", run_config())
    svc.session = StuckSession()
    monkeypatch.setattr("dvf.session.CLOSE_TIMEOUT_S", 0.2)
    t0 = time.monotonic()
    svc.__exit__(None, None, None)
    waited = time.monotonic() - t0
    release.set()
    assert waited < 30, "the close has a deadline"
    assert "did not close within 0.2 s; ending without it" in capsys.readouterr().err
    assert svc.session is None


def test_a_role_process_ends_even_with_a_non_daemon_thread_left(tmp_path):
    """The role commands end the process when done: a leftover non-daemon thread cannot keep it alive."""
    code = ("import threading, sys\n"
            "from dvf.roles.commands import main\n"
            "threading.Thread(target=threading.Event().wait, daemon=False).start()\n"
            "sys.exit(main('node', ['--id', 'D9', '--grid', 'B']))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert "dvf node: error:" in p.stderr and "D9" in p.stderr


# ---- on a whole grid ------------------------------------------------------------------------------------------------


@pytest.mark.distributed
@pytest.mark.timeout(240)
@pytest.mark.parametrize("where", [pytest.param("own", marks=pytest.mark.slow), "elsewhere"])
def test_a_second_instance_of_a_running_node_is_refused_and_the_run_is_unharmed(tmp_path, where):
    """On a whole grid, a second D0 started beside the running one refuses in one line; nothing mixes.

    With its older self's command line it cannot even listen on the socket its older self holds; told to
    listen elsewhere, it is refused by the peers, since its session has its older self's Zenoh id (every
    process of a run has its own, dvf/transport.py member_zid).
    """
    # Long enough that the run outlasts the twin's start and its 3 s of asking to be linked (else the real D0
    # ends first, and the twin finds no run at all).
    learn, evals = 8000, 500  # the twin is gone near tick 4000 here
    up = start_up(tmp_path, "--grid", "B", "--learn-steps", str(learn), "--eval-steps", str(evals), "--links", "tcp")
    try:
        assert started(tmp_path, tick=200)
        argv = [*pid_of(tmp_path, "D0")["argv"], "--connect-timeout", "3"]
        if where == "elsewhere":
            argv[argv.index("--listen") + 1] = free_tcp_endpoint()
        twin = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert up.wait(timeout=180) == 0
    finally:
        stop_group(up)
    assert twin.returncode == 2, twin.stderr
    if where == "own":
        listen = flag_value(pid_of(tmp_path, "D0")["argv"], "--listen")
        assert f"dvf node: error: another process listens on {listen}: this process runs already" in twin.stderr
    else:
        assert "dvf node: error: the peers at tcp/127.0.0.1:" in twin.stderr
        assert "refuse this session's Zenoh id" in twin.stderr
        assert "this process of the run runs already; stop it first" in twin.stderr
    assert len(twin.stderr.strip().splitlines()) == 1
    summary = read_summary(tmp_path)
    assert summary["runs"][0]["cost_series_sha256"] == engine_sha256("B", "dvf", steps_cfg(learn, evals))
