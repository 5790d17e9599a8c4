"""A user's agent (docs/agents.md): the protocol expresses the four, and runs in process and as node processes alike.

The references are independent of the agent path: the fast engine's cost series (tests/helpers.engine_sha256)
for the four built-ins through the adapter, and for a user's agent the in-process run (dvf/engine/agents.py)
against `dvf up` over Zenoh, a clean run and one with a node killed -9 under --recovery exact.
"""

from __future__ import annotations

import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from dvf.config import ALGORITHMS
from dvf.engine.agents import AgentRun, run_agents
from dvf.results import cost_sha256
from node_agent.host import AgentFault
from plant.grid import load_grid
from tests.helpers import (
    ROOT,
    Run,
    dvf_up,
    engine_run,
    last_tick,
    logged,
    pid_of,
    read_summary,
    steps_cfg,
    wait_until,
)

LEARN, EVALS = 1500, 500
EXAMPLES = {"voltage_support": f"{ROOT}/examples/agents/voltage_support.py:VoltageSupport",
            "sarsa": f"{ROOT}/examples/agents/sarsa.py:Sarsa"}  # absolute: the same file from any directory

# A user's agent that goes wrong at one tick in one of four ways; the others are the built-in DVF rule.
BAD_AGENT = '''
import math, time
from node_agent.builtin import TableAgent

class Bad(TableAgent):
    """DVF until tick AT, then {how}."""

    def __init__(self, spec):
        super().__init__(spec, "dvf")

    def act(self, obs, draws):
        a = super().act(obs, draws)
        if obs.tick == {at}:
            how = "{how}"
            if how == "raise":
                raise RuntimeError("boom")
            if how == "range":
                return self.spec.n_actions
            if how == "slow":
                time.sleep({sleep_s})
        return a

    def value(self, obs):
        v = super().value(obs)
        return math.nan if "{how}" == "nan" and obs.tick == {at} else v
'''


def bad_agent(tmp_path: Path, how: str, at: int = 300, sleep_s: float = 0.4) -> str:
    """The name (path.py:Bad) of an agent that goes wrong at tick `at` in the way `how`."""
    f = tmp_path / f"bad_{how}.py"
    f.write_text(BAD_AGENT.format(how=how, at=at, sleep_s=sleep_s))
    return f"{f}:Bad"


@pytest.mark.parametrize("grid", ["B", pytest.param("D", marks=pytest.mark.slow)])
def test_the_builtin_four_through_the_protocol_give_the_engines_cost_series(grid):
    """The adapter (node_agent/builtin.py) run as agents in process equals the fast engine, bit for bit, each rule."""
    cfg, g = steps_cfg(LEARN, EVALS), load_grid(grid)
    for algorithm in ALGORITHMS:
        rec, run = run_agents(g, cfg, 0, lambda _d, a=algorithm: a, algorithm)
        assert run.faults() == []
        assert rec.cost_series_sha256 == cost_sha256(engine_run(grid, algorithm, cfg)[0]), (grid, algorithm)


def test_a_builtin_named_as_a_users_agent_runs_the_same_as_the_builtin():
    """node_agent.builtin:Dvf goes through the registry's module:Class path and gives the built-in's series."""
    cfg, g = steps_cfg(LEARN, EVALS), load_grid("B")
    rec, _ = run_agents(g, cfg, 1, lambda _d: "node_agent.builtin:Dvf", "x")
    assert rec.cost_series_sha256 == cost_sha256(engine_run("B", "dvf", cfg, trial=1)[0])


@pytest.mark.parametrize("how", ["raise", "range", "nan", "slow"])
def test_a_bad_agent_is_out_from_its_tick_and_harms_no_one_else(tmp_path, how):
    """An agent that raises, answers out of range or NaN, or overruns the tick timeout is out from that tick, with
    one line naming it, its node and the tick; its node holds and publishes no value, and the others go on."""
    cfg, g = steps_cfg(LEARN, EVALS), load_grid("B")
    name = bad_agent(tmp_path, how)
    agents = {"D1": name}
    run = AgentRun(g, cfg, 0, lambda d: agents.get(d, "dvf"), tick_timeout_s=0.2)
    cost = run.run()
    assert len(run.faults()) == 1
    line = run.faults()[0]
    assert line.startswith(f"agent {name} of D1 ") and "at tick 300;" in line and "holds its lines" in line, line
    assert "\n" not in line
    d1 = g.node_index("D1")
    assert all(acts[d1] is None for acts in run.actions[300:]) and run.actions[299][d1] is not None
    assert all(v[d1] is None for v in run.values[300:])
    assert all(math.isfinite(v) for vals in run.values for v in vals if v is not None)
    # Up to the fault the run is the clean one; the other distributors kept every update.
    clean = engine_run("B", "dvf", cfg)[0]
    assert np.array_equal(cost[:300], clean[:300]) and not np.array_equal(cost, clean)
    assert all(h.fault is None for h in run.hosts if h.spec.name != "D1")
    assert all(h.calls["learn"][0] == LEARN for h in run.hosts if h.spec.name != "D1")


def test_on_agent_fault_stop_ends_the_in_process_run_with_the_line(tmp_path):
    """--on-agent-fault stop: the first fault ends the run with its one line."""
    cfg, g = steps_cfg(LEARN, EVALS), load_grid("B")
    name = bad_agent(tmp_path, "raise")
    with pytest.raises(AgentFault, match=r"of D1 raised RuntimeError: boom in act\(\) at tick 300; the run stops"):
        AgentRun(g, cfg, 0, lambda d: name if d == "D1" else "dvf", on_fault="stop").run()


# ---- over Zenoh -------------------------------------------------------------------------------------------


def _steps(learn: int = LEARN, evals: int = EVALS) -> tuple[str, ...]:
    return ("--learn-steps", str(learn), "--eval-steps", str(evals))


def _in_process_sha(agents: dict[str, str], learn: int = LEARN, evals: int = EVALS, grid: str = "B") -> str:
    rec, _ = run_agents(load_grid(grid), steps_cfg(learn, evals), 0, lambda d: agents.get(d, agents.get("*", "dvf")),
                        "x")
    return rec.cost_series_sha256


@pytest.mark.distributed
@pytest.mark.timeout(300)
@pytest.mark.parametrize(("cls", "algorithm", "extra"), [
    ("Dvf", "dvf", ()),
    pytest.param("Global", "global", ("--nodes-per-process", "2"), marks=pytest.mark.slow)])
def test_a_users_agent_over_zenoh_gives_the_engines_cost_series(tmp_path, cls, algorithm, extra):
    """dvf up --agent NAME (NAME a built-in rule through the protocol: a UserNode) equals the engine's built-in, alone
    or with distributors grouped in processes, and with the global reward the plant then broadcasts."""
    name = f"node_agent.builtin:{cls}"
    p = dvf_up(tmp_path, "--grid", "B", "--agent", name, *_steps(), *extra)
    assert p.returncode == 0, p.stderr[-2000:]
    s = read_summary(tmp_path)
    assert s["runs"][0]["algorithm"] == name
    assert s["runs"][0]["cost_series_sha256"] == cost_sha256(engine_run("B", algorithm, steps_cfg(LEARN, EVALS))[0])
    assert s["agent_faults"] == [] and s["held_ticks"] == 0
    assert all(n["agent"] == name and n["agent_calls"]["act"]["calls"] == LEARN + EVALS for n in s["nodes"].values())


@pytest.mark.distributed
@pytest.mark.timeout(300)
@pytest.mark.parametrize("example", ["sarsa", pytest.param("voltage_support", marks=pytest.mark.slow)])
def test_each_example_over_zenoh_gives_its_in_process_cost_series(tmp_path, example):
    """dvf up --agent X and the in-process run of X (dvf experiment --agent X) give the same cost_series_sha256."""
    name = EXAMPLES[example]
    p = dvf_up(tmp_path, "--grid", "B", "--agent", name, *_steps())
    assert p.returncode == 0, p.stderr[-2000:]
    s = read_summary(tmp_path)
    assert s["agent_faults"] == [] and s["held_ticks"] == 0
    assert s["runs"][0]["cost_series_sha256"] == _in_process_sha({"*": name})


@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_a_mixed_run_with_a_faulty_agent_over_zenoh_gives_the_in_process_result(tmp_path):
    """--agent D1=BAD beside the built-in DVF: the fault's line reaches the summary, D1 holds from its tick on,
    and the cost series is the in-process run's (a fault is part of the run, not of the transport)."""
    name = bad_agent(tmp_path, "raise")
    out = tmp_path / "run"
    p = dvf_up(out, "--grid", "B", "--algorithm", "dvf", "--agent", f"D1={name}", *_steps())
    assert p.returncode == 0, p.stderr[-2000:]
    s = read_summary(out)
    assert s["runs"][0]["algorithm"] == f"dvf+D1={name}"
    assert len(s["agent_faults"]) == 1 and "of D1 raised RuntimeError: boom in act() at tick 300" in \
        s["agent_faults"][0]
    assert s["runs"][0]["cost_series_sha256"] == _in_process_sha({"D1": name})
    assert s["nodes"]["D1"]["agent_fault"] == s["agent_faults"][0]
    assert logged(out, "agent-fault", who="node/D1")[0]["tick"] == 300


@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_on_agent_fault_stop_ends_a_distributed_run_in_one_line_with_its_checkpoints(tmp_path):
    """--on-agent-fault stop: dvf up ends non-zero with the fault's line; every node's checkpoint is written."""
    name = bad_agent(tmp_path, "nan")
    out = tmp_path / "run"
    p = dvf_up(out, "--grid", "B", "--agent", f"D2={name}", "--on-agent-fault", "stop", *_steps())
    assert p.returncode != 0
    assert f"agent {name} of D2 answered value() = nan" in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]
    ckpts = {f.name for f in (out / "checkpoints").glob("node-*.ckpt")}
    assert {f"node-{d}.ckpt" for d in load_grid("B").distributors} <= ckpts


@pytest.mark.distributed
@pytest.mark.timeout(400)
def test_a_users_agent_killed_and_restarted_under_exact_recovery_gives_the_clean_cost_series(tmp_path):
    """A node running a user's agent killed -9 and restarted under --recovery exact rolls back to its snapshot
    (the agent's state_dict) and the run gives the cost series of the in-process run."""
    learn, evals, every = 4000, 1000, 250
    name = EXAMPLES["sarsa"]
    with Run(tmp_path, "--grid", "B", "--agent", f"D1={name}", *_steps(learn, evals), "--checkpoint-every",
             str(every), "--recovery", "exact") as run:
        assert wait_until(lambda: last_tick(tmp_path) > 1500, 120), "the run did not get going"
        row = pid_of(tmp_path, "D1")
        os.kill(row["pid"], signal.SIGKILL)
        assert wait_until(lambda: logged(tmp_path, "leave", role="node", id="D1"), 20)
        run.restart(row)
        assert run.up.wait(timeout=240) == 0
    s = read_summary(tmp_path)
    rollbacks = logged(tmp_path, "rollback")
    assert len(rollbacks) >= 2 and rollbacks[-1]["tick"] > 0
    assert s["held_ticks"] == 0
    assert s["runs"][0]["cost_series_sha256"] == _in_process_sha({"D1": name}, learn, evals)


def test_a_forged_agent_fault_changes_nothing_and_a_real_one_stops_only_a_stop_run(tmp_path):
    """The orchestrator takes an agent-fault only from a node this run gave a user's agent, and stops only a run
    started with --on-agent-fault stop: a forged event (another node, or stop=True in a continue run) does nothing."""
    from dvf import wire
    from orchestrator.service import Orchestrator
    from tests.helpers import offline, run_config

    def event(rc, node: str, stop: bool) -> tuple[wire.Log, str]:
        data = {"agent": "x", "line": f"agent x of {node} raised", "stop": stop}
        return wire.Log(rc.run_id, 50, node, event="agent-fault", data=data), f"dvf/x/log/node/{node}"

    for mode in ("continue", "stop"):
        rc = run_config(agents=(("D1", "node_agent.builtin:Dvf"),), on_agent_fault=mode)
        orch = Orchestrator(offline("orchestrator", "orchestrator", rc), rc, tmp_path / mode, progress=False)
        try:
            orch._on_log(*event(rc, "D0", True))  # D0 runs the built-in dvf: no agent of its own to fault
            assert orch.agent_faults == {} and orch.agent_stop is None
            orch._on_log(*event(rc, "D1", mode == "continue"))  # what the event says of stopping is not trusted
            assert orch.agent_faults == {"D1": "agent x of D1 raised"}
            assert orch.agent_stop == (None if mode == "continue" else "agent x of D1 raised")
        finally:
            orch.events.close()
