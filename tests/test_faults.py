"""Faults: nodes killed and rejoined, checkpoints restored, restarts under a flood of bad messages."""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from dvf import checkpoint
from tests.helpers import (
    DVF,
    ROOT,
    Run,
    alive,
    assert_every_tick_has_its_cost,
    flag_value,
    last_tick,
    logged,
    output_path,
    pid_of,
    publish_forgeries,
    read_events,
    read_pids,
    read_summary,
    start_up,
    stop_group,
    wait_until,
)

pytestmark = pytest.mark.distributed


def q_sha_of_checkpoint(path: Path) -> str:
    arrays, _meta = checkpoint.load(path)
    return hashlib.sha256(arrays["q"].tobytes()).hexdigest()


@pytest.mark.timeout(240)
def test_kill_9_and_rejoin_a_node(tmp_path):
    """A node killed with -9 is noticed within a second, the grid ticks on without it, and restarted it restores
    its last checkpoint and rejoins."""
    # 5000 ticks: D1 is killed after tick 900 and rejoins near tick 1400 here.
    with Run(tmp_path, "--grid", "B", "--algorithm", "dvf", "--learn-steps", "5000", "--eval-steps", "0",
             "--checkpoint-every", "300") as run:
        assert wait_until(lambda: last_tick(tmp_path) > 900, 90), "run did not get going"
        victim = pid_of(tmp_path, "D1")
        t_kill = time.time()
        os.kill(victim["pid"], signal.SIGKILL)
        assert wait_until(lambda: logged(tmp_path, "leave", id="D1"), 10)
        leave = logged(tmp_path, "leave", id="D1")[0]
        detect_s = leave["time"] - t_kill
        assert detect_s < 1.0, detect_s
        # The others go on ticking while D1 is gone, its lines held.
        t_gone = last_tick(tmp_path)
        assert wait_until(lambda: last_tick(tmp_path) > t_gone + 200, 30), "the grid stalled without D1"
        ckpt = tmp_path / "checkpoints" / "node-D1.ckpt"
        assert ckpt.exists()
        sha_before = q_sha_of_checkpoint(ckpt)
        t_restart = time.time()
        restarted = run.restart(victim)
        assert wait_until(lambda: logged(tmp_path, "restore", who="node/D1"), 30)
        restore = logged(tmp_path, "restore", who="node/D1")[0]
        assert restore["q_sha256"] == sha_before  # the table after restore is the last checkpoint
        assert wait_until(lambda: logged(tmp_path, "joined", who="node/D1"), 30)
        joined = logged(tmp_path, "joined", who="node/D1")[0]
        rejoin_s = joined["time"] - t_restart
        assert run.up.wait(timeout=150) == 0
        restarted.wait(timeout=30)
        summary = read_summary(tmp_path)
        held = [e for e in read_events(tmp_path) if e["event"] == "cost" and "D1" in e.get("held", [])]
        assert 0 < len(held) < 5000
        assert summary["nodes"]["D1"]["updates"] > 0
        # The summary says why this result may differ from a run without the kill.
        assert summary["held_ticks"] >= len(held)
        severed = {(s["node"], s["neighbour"]) for s in summary["severed"]}
        # The restarted D1 may go on without a neighbour for a few ticks while their link comes back: that span
        # is real and listed too, but it is the neighbours' spans without D1 this test is about.
        assert {("D0", "D1"), ("D2", "D1")} <= severed
        assert {node for node, neighbour in severed if neighbour != "D1"} <= {"D1"}, severed
        reasons = summary["may_differ_from_clean_run"]
        assert reasons[0] == f"{summary['held_ticks']} held ticks (a node's request missed its tick)"
        assert any(r.startswith("node/D1 restarted from its checkpoint of tick ") for r in reasons)
        print(f"loss detected in {detect_s * 1000:.1f} ms; rejoined {rejoin_s:.2f} s after the restart "
              f"(process start included); {len(held)} ticks held while D1 was away")


@pytest.mark.timeout(240)
def test_neighbours_cut_off_by_a_frozen_node_see_it_again_and_the_summary_says_for_which_ticks(tmp_path):
    """A node frozen (SIGSTOP) for 3 s is a link that flaps for its neighbours: they go on without it, hear it
    again once it thaws, and summary.json lists each span and the held ticks as causes the result may differ."""
    with Run(tmp_path, "--grid", "B", "--algorithm", "dvf", "--learn-steps", "8000", "--eval-steps", "0") as run:
        assert wait_until(lambda: last_tick(tmp_path) > 900, 90), "run did not get going"
        victim = pid_of(tmp_path, "D1")["pid"]
        os.kill(victim, signal.SIGSTOP)
        try:
            assert wait_until(lambda: len(logged(tmp_path, "neighbour-left", neighbour="D1")) == 2, 10)
            t_gone = last_tick(tmp_path)
            assert wait_until(lambda: last_tick(tmp_path) > t_gone + 100, 30), "the grid stalled without D1"
        finally:
            os.kill(victim, signal.SIGCONT)
        assert wait_until(lambda: len(logged(tmp_path, "neighbour-joined", neighbour="D1")) == 2, 30), \
            "D1's neighbours never heard it again"
        assert run.up.wait(timeout=150) == 0
    summary = read_summary(tmp_path)
    spans = {(s["node"], s["neighbour"]): s for s in summary["severed"]}
    # Thawed, D1 may itself find the links its neighbours closed and go on without them until they are back:
    # that span is real and is listed too, but it is the neighbours' spans this test is about.
    assert {("D0", "D1"), ("D2", "D1")} <= set(spans)
    assert {node for node, neighbour in spans if neighbour != "D1"} <= {"D1"}, spans
    spans = {key: span for key, span in spans.items() if key[1] == "D1"}
    for (node, _), span in spans.items():
        joined = logged(tmp_path, "neighbour-joined", who=f"node/{node}", neighbour="D1")[0]
        left = logged(tmp_path, "neighbour-left", who=f"node/{node}", neighbour="D1")[0]
        assert (span["from_tick"], span["to_tick"]) == (left["tick"], joined["first_tick"])
        assert 900 < span["from_tick"] < span["to_tick"] < 8000
    reasons = summary["may_differ_from_clean_run"]
    assert reasons[0] == f"{summary['held_ticks']} held ticks (a node's request missed its tick)"
    assert summary["held_ticks"] > 0
    assert sum("went on without neighbour D1 from tick" in r for r in reasons) == 2
    said = output_path(tmp_path).read_text()  # dvf up prints each cause after its result
    assert f"  may differ from a run without faults: {reasons[0]}" in said


@pytest.mark.timeout(240)
def test_sigterm_saves_the_table_and_a_restart_restores_it(tmp_path):
    """SIGTERM makes a node save its table; restarted, it restores that table at that tick."""
    with Run(tmp_path, "--grid", "B", "--algorithm", "dreward", "--learn-steps", "4000", "--eval-steps", "0") as run:
        assert wait_until(lambda: last_tick(tmp_path) > 600, 90)  # D2 is back near tick 900 here
        victim = pid_of(tmp_path, "D2")
        os.kill(victim["pid"], signal.SIGTERM)
        assert wait_until(lambda: not alive(victim["pid"]), 15)
        ckpt = tmp_path / "checkpoints" / "node-D2.ckpt"
        _arrays, meta = checkpoint.load(ckpt)
        assert meta["tick"] > 600 and meta["id"] == "D2"
        sha = q_sha_of_checkpoint(ckpt)
        run.restart(victim)
        assert wait_until(lambda: logged(tmp_path, "restore", who="node/D2"), 30)
        restore = logged(tmp_path, "restore", who="node/D2")[0]
        assert restore["q_sha256"] == sha and restore["checkpoint_tick"] == meta["tick"]
        assert run.up.wait(timeout=150) == 0


@pytest.mark.timeout(120)
def test_corrupt_checkpoint_is_refused_and_kept(tmp_path):
    """A node refuses a corrupt checkpoint in one line naming it, exits 2, and leaves the file as it was."""
    ckpt = tmp_path / "node-D0.ckpt"
    ckpt.write_bytes(b"not a checkpoint at all")
    p = subprocess.run([*DVF, "node", "--id", "D0", "--grid", "B", "--checkpoint-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and str(ckpt) in p.stderr
    assert ckpt.read_bytes() == b"not a checkpoint at all"


@pytest.mark.slow  # 45 s: CI runs it with the slow tests
@pytest.mark.timeout(600)
def test_chaos_random_kills_restarts_and_bursts_of_bad_messages(tmp_path):
    """Grid D runs to the end through three random node kills, their restarts and a stream of forged messages,
    losing no tick; each restored table is that node's last checkpoint."""
    rnd = random.Random(7)
    stop, sent = threading.Event(), [0]
    faults = []
    th = None
    with Run(tmp_path, "--grid", "D", "--algorithm", "dvf", "--learn-steps", "4000", "--eval-steps", "0",
             "--checkpoint-every", "200", "--tick-timeout", "2") as run:
        try:
            assert wait_until(lambda: last_tick(tmp_path) > 300, 90), "run did not get going"
            orch = pid_of(tmp_path, "orchestrator")
            endpoint, run_id = flag_value(orch["argv"], "--listen"), flag_value(orch["argv"], "--run-id")
            th = threading.Thread(target=publish_forgeries, args=(endpoint, run_id, stop, sent, 500), daemon=True)
            th.start()
            current = {r["id"]: r for r in read_pids(tmp_path) if r["role"] == "node"}
            for victim in rnd.sample(sorted(current), 3):
                row = current[victim]
                t0 = last_tick(tmp_path)
                os.kill(row["pid"], signal.SIGKILL)
                earlier = sum(f[0] == victim for f in faults)  # kills of this node before this one
                assert wait_until(lambda v=victim, n=earlier: len(logged(tmp_path, "leave", id=v)) > n, 10)
                assert wait_until(lambda t0=t0: last_tick(tmp_path) > t0 + 100, 30), "stalled after a kill"
                sha = q_sha_of_checkpoint(tmp_path / "checkpoints" / f"node-{victim}.ckpt")
                current[victim] = {**row, "pid": run.restart(row).pid}
                faults.append((victim, sha))
                assert wait_until(lambda v=victim, n=earlier: len(logged(tmp_path, "restore", who=f"node/{v}")) > n, 30)
            assert run.up.wait(timeout=420) == 0  # 4000 ticks of grid D; the third rejoin comes near tick 900
        finally:
            stop.set()
            if th is not None:
                th.join(timeout=10)
    ev = read_events(tmp_path)
    restores = [e for e in ev if e["event"] == "restore"]
    for victim, sha in faults:  # every table after a restore is that node's last checkpoint
        assert any(e["who"] == f"node/{victim}" and e["q_sha256"] == sha for e in restores), victim
    assert sum(e["event"] == "leave" for e in ev) >= len(faults)
    assert any(e["event"] == "done" for e in ev)
    summary = read_summary(tmp_path)
    assert sum(sum(v.values()) for v in summary["bad_messages"].values()) > 50
    assert_every_tick_has_its_cost(tmp_path, summary)  # no tick lost


@pytest.mark.slow  # half a minute: CI runs it with the slow tests
@pytest.mark.timeout(240)
def test_the_plant_killed_and_restarted_resumes_from_its_checkpoint(tmp_path):
    """The plant killed with -9 and restarted resumes from its checkpoint, every node rewinds with it, no tick lost."""
    with Run(tmp_path, "--grid", "B", "--algorithm", "dvf", "--learn-steps", "6000", "--eval-steps", "0",
             "--checkpoint-every", "300", "--tick-timeout", "2") as run:
        assert wait_until(lambda: last_tick(tmp_path) > 1000, 90), "run did not get going"
        plant = pid_of(tmp_path, "plant")
        os.kill(plant["pid"], signal.SIGKILL)
        assert wait_until(lambda: logged(tmp_path, "leave", role="plant"), 10)
        _arrays, meta = checkpoint.load(tmp_path / "checkpoints" / "plant.ckpt")
        run.restart(plant)
        assert wait_until(lambda: logged(tmp_path, "restore", who="plant/plant"), 30)
        restore = logged(tmp_path, "restore", who="plant/plant")[0]
        assert restore["checkpoint_tick"] == meta["tick"] and meta["tick"] % 300 == 0
        assert run.up.wait(timeout=180) == 0
        summary = read_summary(tmp_path)
        assert_every_tick_has_its_cost(tmp_path, summary)
        rewinds = [e for e in read_events(tmp_path) if e["event"] == "rewind"]
        assert len({e["who"] for e in rewinds}) == 4  # every node followed the plant back


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_plant_that_leaves_for_good_ends_the_run_in_one_line_that_says_how_to_go_on(tmp_path):
    """The plant stopped (SIGTERM) and not started again: after the start timeout the orchestrator says so."""
    up = start_up(tmp_path, "--grid", "B", "--learn-steps", "100000", "--eval-steps", "0", "--start-timeout", "20")
    try:
        assert wait_until(lambda: last_tick(tmp_path) > 300, 90), "run did not get going"
        os.kill(pid_of(tmp_path, "plant")["pid"], signal.SIGTERM)
        assert up.wait(timeout=120) == 2
    finally:
        stop_group(up)
    lines = output_path(tmp_path).read_text().strip().splitlines()
    assert len(lines) >= 1 and lines[-1].startswith("dvf orchestrator: error: the plant left at tick "), lines[-3:]
    assert "within 20 s" in lines[-1] and "pids.json" in lines[-1] and "dvf up --resume" in lines[-1]
    assert (tmp_path / "checkpoints" / "plant.ckpt").exists()  # what it learned is kept for the resume


@pytest.mark.slow  # half a minute: CI runs it with the slow tests (tests/test_recovery.py resumes exactly by default)
@pytest.mark.timeout(240)
def test_a_stopped_run_resumes_with_dvf_up_resume(tmp_path):
    """A run stopped by Ctrl-C resumes with dvf up --resume from every role's checkpoint and finishes every tick."""
    up = start_up(tmp_path, "--grid", "B", "--algorithm", "dreward", "--learn-steps", "3000", "--eval-steps", "500",
                  "--checkpoint-every", "500")
    try:
        assert wait_until(lambda: last_tick(tmp_path) > 1500, 90), "run did not get going"
        os.killpg(up.pid, signal.SIGINT)  # Ctrl-C: every process saves and exits
        up.wait(timeout=30)
    finally:
        if up.poll() is None:
            stop_group(up)
    ck = tmp_path / "checkpoints"
    assert {p.name for p in ck.iterdir()} >= {"plant.ckpt", "orchestrator.ckpt", *(f"node-D{i}.ckpt" for i in range(4))}
    stopped_at = last_tick(tmp_path)
    p = subprocess.run([*DVF, "up", "--resume", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert p.returncode == 0, p.stderr[-2000:]
    assert_every_tick_has_its_cost(tmp_path, read_summary(tmp_path))
    ev = read_events(tmp_path)
    who = {e["who"] for e in ev if e["event"] == "restore"}
    assert {"plant/plant", "orchestrator/orchestrator", "node/D0", "node/D3"} <= who
    assert last_tick(tmp_path) == 3499 and stopped_at < 3499


def test_resume_without_a_run_is_one_clear_line(tmp_path):
    """dvf up --resume on a directory that holds no run exits 2 with one line naming pids.json."""
    p = subprocess.run([*DVF, "up", "--resume", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "pids.json" in p.stderr and len(p.stderr.strip().splitlines()) == 1


@pytest.mark.timeout(240)
def test_the_orchestrator_killed_and_restarted_finishes_the_run(tmp_path):
    """The orchestrator killed with -9 and restarted restores its checkpoint and finishes the run, every tick costed."""
    with Run(tmp_path, "--grid", "B", "--algorithm", "dvf", "--learn-steps", "3000", "--eval-steps", "500",
             "--checkpoint-every", "300") as run:
        assert wait_until(lambda: last_tick(tmp_path) > 1200, 90), "run did not get going"
        orch = pid_of(tmp_path, "orchestrator")
        os.kill(orch["pid"], signal.SIGKILL)
        time.sleep(1.0)  # a deliberate outage of the orchestrator (the plant stops at its grant)
        restarted = run.restart(orch)
        assert restarted.wait(timeout=180) == 0
        run.up.wait(timeout=60)
    assert_every_tick_has_its_cost(tmp_path, read_summary(tmp_path))
    assert logged(tmp_path, "restore", who="orchestrator/orchestrator")
