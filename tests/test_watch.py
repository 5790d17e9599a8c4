"""`dvf watch RUN_DIR`: a run found by its output directory (endpoint and run id from pids.json), live or finished."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from dvf import wire
from dvf.cli import launcher, watch
from dvf.cli.main import build_parser
from dvf.command import run as run_command
from dvf.session import Item
from tests.helpers import DVF, ROOT, engine_sha256, read_summary, start_up, started, steps_cfg, stop_group

RUN = "B-dvf-s0-t0"
COMMON = ["--grid", "B", "--algorithm", "dvf", "--trial", "0", "--run-id", RUN]


def dvf_watch(*argv: str) -> int:
    """`dvf watch ARGV` in this process (for the paths that open no session); its exit code."""
    return run_command(build_parser(), ["watch", *argv])


def dead_pid() -> int:
    """The pid of a process that has ended."""
    p = subprocess.Popen([sys.executable, "-c", ""])
    p.wait()
    return p.pid


def write_pids(out, topology: str = "mesh", links: str = "tcp", common: list[str] = COMMON) -> list[dict]:
    """A pids.json as dvf up writes it (launcher.process_table), every process ended; returns its rows."""
    out.mkdir(parents=True, exist_ok=True)
    rows = launcher.process_table("B", common, out, topology=topology, links=links)
    pid = dead_pid()
    for r in rows:
        r["pid"] = pid
    (out / "pids.json").write_text(json.dumps(rows, indent=1))
    return rows


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


# ---- a directory that is not a run's, a finished run ------------------------------------------------


def test_a_directory_without_pids_json_is_one_line_naming_it(tmp_path, capsys):
    """No pids.json in RUN_DIR (or no RUN_DIR at all): exit 2, one line naming the file and the fix."""
    assert dvf_watch(str(tmp_path)) == 2
    line = one_line(capsys.readouterr().err)
    assert str(tmp_path / "pids.json") in line and "no such file" in line and "dvf up" in line and "--connect" in line
    assert dvf_watch(str(tmp_path / "nowhere")) == 2
    line = one_line(capsys.readouterr().err)
    assert f"{tmp_path / 'nowhere'}: no such directory" in line and "--out directory of a dvf up run" in line


@pytest.mark.parametrize("text", ["{not json", "[]", '{"role": "orchestrator"}', '[{"role": "plant", "argv": []}]',
                                  '[{"role": "orchestrator", "argv": [1, 2]}]'])
def test_a_corrupt_pids_json_is_one_line_naming_it(tmp_path, capsys, text):
    """A pids.json that is not JSON, or not dvf up's rows: exit 2, one line naming the file and the fix."""
    (tmp_path / "pids.json").write_text(text)
    assert dvf_watch(str(tmp_path)) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"dvf watch: error: {tmp_path / 'pids.json'}: not ")
    assert "written by dvf up" in line and "--out directory" in line


def test_a_finished_run_prints_its_result_in_one_line(tmp_path, capsys):
    """Every process of pids.json ended and summary.json written: its result in one line, exit 0."""
    write_pids(tmp_path)
    sha = "a411238ee31c06a1" + "0" * 48
    (tmp_path / "summary.json").write_text(json.dumps({
        "run_id": RUN, "ticks_per_second": 320.6,
        "runs": [{"grid": "B", "algorithm": "dvf", "trial": 0, "eval_avg_cost": 115.99, "cost_series_sha256": sha}]}))
    assert dvf_watch(str(tmp_path), "--seconds", "3") == 0
    out = capsys.readouterr()
    assert out.err == ""
    assert one_line(out.out) == (f"run {RUN} ({tmp_path}) has ended: B/dvf trial 0: eval avg cost 115.99, "
                                 f"320.6 ticks/s, cost_series_sha256 a411238ee31c06a1...")


def test_a_stopped_run_without_summary_says_how_to_continue_it(tmp_path, capsys):
    """Every process ended, no summary.json (stopped, or failed): one line pointing to its files and --resume."""
    write_pids(tmp_path)
    assert dvf_watch(str(tmp_path)) == 0
    line = one_line(capsys.readouterr().out)
    assert f"run {RUN} ({tmp_path}) is not running" in line and f"dvf up --resume {tmp_path}" in line


# ---- what pids.json says: the endpoint, the mode, the run id ---------------------------------------------


def test_the_endpoint_and_mode_come_from_each_topology(tmp_path):
    """A mesh is joined as a peer of the orchestrator's --listen and of every other process's fixed one (a port
    0 is left to gossip); a router as its client."""
    rows = launcher.process_table("B", COMMON, tmp_path / "tcp", topology="mesh", links="tcp")
    orch = watch.flag_of(rows[0]["argv"], "--listen")
    assert orch.startswith("tcp/127.0.0.1:")
    fixed = [ep for r in rows[1:] if not (ep := watch.flag_of(r["argv"], "--listen")).endswith(":0")]
    assert watch.endpoints_of(rows) == ((orch, *fixed), "peer")

    rows = launcher.process_table("B", COMMON, tmp_path / "router", topology="router", links="tcp")
    assert rows[0]["role"] == "router"
    assert watch.endpoints_of(rows) == ((watch.flag_of(rows[0]["argv"], "--listen"),), "client")

    out = tmp_path / "unix"
    rows = launcher.process_table("B", COMMON, out, topology="mesh", links="unix")
    try:
        eps, mode = watch.endpoints_of(rows)
        socks = launcher.socket_dir(out)
        assert mode == "peer" and eps[0] == f"unixsock-stream/{socks / 'orchestrator.sock'}"
        assert set(eps[1:]) == {f"unixsock-stream/{socks / n}.sock" for n in
                                ("plant", "node-D0", "node-D1", "node-D2", "node-D3")}
    finally:
        launcher.socket_dir(out).rmdir()


def test_the_run_id_comes_from_pids_json_else_summary_else_events(tmp_path):
    """The orchestrator's --run-id first; without one, summary.json's run_id, then events.jsonl's run event."""
    rows = write_pids(tmp_path, common=[a for a in COMMON if a not in ("--run-id", RUN)])
    assert "--run-id" not in rows[0]["argv"]
    assert watch.run_id_of(tmp_path, rows) is None
    (tmp_path / "events.jsonl").write_text(json.dumps({"time": 0.0, "event": "run", "run": "from-events"}) + "\n")
    assert watch.run_id_of(tmp_path, rows) == "from-events"
    (tmp_path / "summary.json").write_text(json.dumps({"run_id": "from-summary"}))
    assert watch.run_id_of(tmp_path, rows) == "from-summary"
    assert watch.run_id_of(tmp_path, write_pids(tmp_path)) == RUN


def test_connect_without_run_id_or_run_dir_is_one_line(capsys):
    """--connect alone names no run: exit 2, one line naming --run-id and RUN_DIR."""
    assert dvf_watch("--connect", "tcp/127.0.0.1:7447") == 2
    line = one_line(capsys.readouterr().err)
    assert "--connect needs --run-id" in line and "RUN_DIR" in line


def test_the_inbox_never_waits_and_stays_bounded():
    """Zenoh's threads put into the watcher's inbox without waiting: costs bounded, values latest per key only."""
    box = watch.Latest()
    for t in range(3 * watch.COSTS_KEPT):
        box.put(Item(wire.Cost.KIND, "dvf/r/cost", b"%d" % t, False))
        box.put(Item(wire.Neighbour.KIND, f"dvf/r/nb/D{t % 4}", b"%d" % t, False))
    box.put(Item("alive", "dvf/r/alive/plant/plant/x", b"", False))
    items = box.drain()
    assert items[0].tag == "alive"
    costs = [i for i in items if i.tag == wire.Cost.KIND]
    assert len(costs) == watch.COSTS_KEPT and costs[-1].payload == b"%d" % (3 * watch.COSTS_KEPT - 1)
    values = sorted(int(i.payload) for i in items if i.tag == wire.Neighbour.KIND)
    assert values == list(range(3 * watch.COSTS_KEPT - 4, 3 * watch.COSTS_KEPT))
    assert box.drain() == []


# ---- beside a live dvf up -----------------------------------------------------------------------------

LEARN, EVAL = 9000, 1000


@pytest.mark.slow  # tests/test_deploy.py watches a live grid in the default run; CI runs this one too
@pytest.mark.distributed
@pytest.mark.timeout(240)
def test_dvf_watch_run_dir_lists_every_member_of_a_live_default_run(tmp_path):
    """`dvf watch RUN_DIR --seconds 3` beside a default dvf up (unix sockets, a mesh) lists every member, up,
    and the run's result is still the engine's."""
    out = tmp_path / "up"
    up = start_up(out, "--grid", "B", "--learn-steps", str(LEARN), "--eval-steps", str(EVAL))
    try:
        assert started(out, 90), "the run did not tick"
        p = subprocess.run([*DVF, "watch", str(out), "--seconds", "3"], capture_output=True, text=True, timeout=60,
                           cwd=ROOT)
        assert p.returncode == 0, p.stderr
        assert "has ended" not in p.stdout, "the run ended while watched: give it more steps"
        last = p.stdout.strip().split(f"run {RUN}: ")[-1]
        assert "ticks/s" in last and "tick None" not in last, last
        for who in ("orchestrator/orchestrator", "plant/plant", "node/D0", "node/D1", "node/D2", "node/D3"):
            assert any(line.split()[:2] == [who, "up"] for line in last.splitlines()), (who, last)
        assert up.wait(timeout=200) == 0
    finally:
        stop_group(up, signal.SIGINT)
    assert read_summary(out)["runs"][0]["cost_series_sha256"] == engine_sha256("B", "dvf", steps_cfg(LEARN, EVAL))
