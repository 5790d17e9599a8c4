"""When a process fails or never joins, dvf up and the orchestrator say which one, how far it got and what the
others wait for, in one line each, at once."""

from __future__ import annotations

import signal
import subprocess
import time
import uuid

import pytest

from dvf import wire
from dvf.cli import launcher
from orchestrator.service import Orchestrator
from tests.helpers import DVF, ROOT, alive, offline, read_events, read_pids, run_config


def test_a_start_that_times_out_says_how_far_each_missing_process_got(tmp_path):
    """The orchestrator's start-timeout text names each missing process and how far it got (no token seen, or
    linked but not ready), with what it said it waits for, cut to 8 names of at most 64 characters."""
    rc = run_config()
    orch = Orchestrator(offline("orchestrator", "orchestrator", rc), rc, tmp_path, progress=False)
    try:
        orch.ready = {"plant/plant": "i0", "node/D0": "i1"}
        orch.svc.members.update(orch.keys.alive("node", "D2", "0" * 24), False)  # linked, never ready
        orch.svc.members.update(orch.keys.alive("node", "D1", "0" * 24), False)
        # D1 said what it waits for (the untrusted list is cut to 8 names of at most 64 characters).
        orch._on_log(wire.Log(rc.run_id, 0, "D1", event="waiting", data={"missing": ["node/D3", "x" * 99] * 9}),
                     "dvf/x/log/node/D1")
        text = orch._missing()
    finally:
        orch.events.close()
    assert orch.waiting["node/D1"] == ["node/D3", "x" * 64] * 4
    assert text == ("node/D3 (1: no token seen: not started, still starting, or not linked to this process); "
                    f"node/D1 (waits for {', '.join(['node/D3', 'x' * 64] * 4)}), node/D2 (2: linked, not ready: "
                    "waiting for their own peers, or running another configuration)")


def test_dvf_up_says_which_missing_process_runs_unlinked_and_what_the_others_wait_for(tmp_path, capfd):
    """A node that runs but cannot reach the run (a wrong --connect) is named as such by dvf up, and its
    neighbours say they wait for it."""
    from dvf.transport import free_tcp_endpoint

    common = ["--grid", "B", "--learn-steps", "50", "--eval-steps", "0", "--run-id", f"unlinked-{uuid.uuid4().hex[:8]}",
              "--start-timeout", "8", "--checkpoint-dir", str(tmp_path / "checkpoints")]
    rows = launcher.process_table("B", common, tmp_path, free_tcp_endpoint())
    d3 = next(r for r in rows if r["id"] == "D3")
    for k, flag in enumerate(d3["argv"]):  # the orchestrator's, the plant's and D2's: nobody listens there
        if flag == "--connect":
            d3["argv"][k + 1] = free_tcp_endpoint()
    old = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    try:
        code = launcher._launch(rows, tmp_path)
    finally:
        signal.signal(signal.SIGTERM, old[0])
        signal.signal(signal.SIGINT, old[1])
    err = capfd.readouterr().err
    assert code == 2, err
    assert "node/D3 (1: no token seen" in err, err
    assert "waits for node/D3" in err, err  # D3's neighbours are linked and say they wait for it
    line = next(x for x in err.splitlines() if x.startswith("dvf up: node/D3:"))
    assert f"running (pid {d3['pid']}) but never linked to the orchestrator" in line, line
    timeout = [e for e in read_events(tmp_path) if e["event"] == "start-timeout"]
    assert timeout and timeout[0]["unseen"] == ["node/D3"], timeout


@pytest.mark.distributed
@pytest.mark.timeout(120)
def test_a_failed_child_ends_dvf_up_at_once_with_its_error_line(tmp_path):
    """A node refusing a truncated checkpoint ends dvf up at once (not after a stall) with that node's error line."""
    ckpt = tmp_path / "ck"
    ckpt.mkdir()
    (ckpt / "node-D0.ckpt").write_bytes(b"DVFCKPT1" + b"\x00" * 20)
    t0 = time.monotonic()
    p = subprocess.run([*DVF, "up", "--grid", "B", "--learn-steps", "2000", "--eval-steps", "0", "--checkpoint-dir",
                        str(ckpt), "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True,
                       timeout=100)
    took = time.monotonic() - t0
    assert p.returncode == 2, p.stderr
    line = [x for x in p.stderr.splitlines() if x.startswith("dvf up: node D0 failed")]
    assert line and str(ckpt / "node-D0.ckpt") in line[0] and "delete or move it away" in line[0], p.stderr
    assert took < 60, f"took {took:.0f} s"
    assert not any(alive(r["pid"]) for r in read_pids(tmp_path / "out"))


def test_the_summary_lists_what_may_make_a_result_differ_from_a_clean_runs(tmp_path):
    """Neighbour spans from the nodes' own logs (a rejoin closes one, the run's end closes the rest), restarts under
    continue, held ticks first; a forged neighbour name or a sender that is no node adds nothing."""
    rc = run_config()
    orch = Orchestrator(offline("orchestrator", "orchestrator", rc), rc, tmp_path, progress=False)
    try:
        orch.taking_costs = True

        def log(who: str, tick: int, event: str, **data) -> None:
            ident = who.split("/")[1]
            orch._on_log(wire.Log(rc.run_id, tick, ident, event=event, data=data), f"dvf/{rc.run_id}/log/{who}")

        log("node/D0", 100, "neighbour-left", neighbour="D1")
        log("node/D0", 100, "neighbour-left", neighbour="D9")  # no such distributor: ignored
        log("plant/plant", 100, "neighbour-left", neighbour="D1")  # not a node: ignored
        log("node/D2", 120, "neighbour-left", neighbour="D1")
        log("node/D0", 180, "neighbour-joined", neighbour="D1", first_tick=175)
        log("node/D1", 150, "restore", checkpoint_tick=150)
        assert orch.departures.severed(1000) == [
            {"node": "D0", "neighbour": "D1", "from_tick": 100, "to_tick": 175},
            {"node": "D2", "neighbour": "D1", "from_tick": 120, "to_tick": 1000}]
        assert orch.departures.reasons(3, 1000) == [
            "3 held ticks (a node's request missed its tick)",
            "D0 went on without neighbour D1 from tick 100 to 175",
            "D2 went on without neighbour D1 from tick 120 to 1000",
            "node/D1 restarted from its checkpoint of tick 150 and rejoined (--recovery continue)"]
        assert orch.departures.reasons(0, 1000)[0].startswith("D0 went on without")  # no held ticks: no such line
    finally:
        orch.events.close()
