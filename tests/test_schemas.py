"""The output files hold to their JSON Schemas (docs/schemas/, draft 2020-12): summary.json of `dvf experiment`,
`dvf table` and `dvf up`, every line of events.jsonl and pids.json, each from a real run.

A change to an output without its schema fails here: the schemas list every field (`required`, and
`additionalProperties: false` where the keys are fixed), and the event kinds and summary fields the code
can write (read from its source) must be those the schemas know, so a new kind fails even in a run that
never writes it.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import json
import os
import subprocess
from pathlib import Path

import jsonschema
import pytest

from dvf.cli.launcher import process_table
from dvf.config import ExperimentConfig, ProtocolConfig
from dvf.results import RunRecord, record, write_summary
from tests.helpers import DVF, ROOT, dvf_up, read_events, read_pids, read_summary

SCHEMAS = ROOT / "docs" / "schemas"
SMALL = ["--trials", "2", "--learn-steps", "600", "--eval-steps", "300", "--workers", "1", "--quiet"]


def schema(name: str) -> dict:
    return json.loads((SCHEMAS / f"{name}.schema.json").read_text())


def validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(schema(name), format_checker=jsonschema.FormatChecker())


def errors(name: str, doc) -> list[str]:
    """Every way doc breaks the schema, one line each (path: message)."""
    return [f"{'/'.join(map(str, e.absolute_path)) or '(top)'}: {e.message[:300]}"
            for e in sorted(validator(name).iter_errors(doc), key=lambda e: list(map(str, e.absolute_path)))]


def assert_valid(name: str, doc, where: str) -> None:
    bad = errors(name, doc)
    assert not bad, f"{where} breaks docs/schemas/{name}.schema.json:\n" + "\n".join(bad[:20])


def assert_events_valid(out: Path) -> list[dict]:
    events = read_events(out)
    assert events, f"{out}/events.jsonl is empty"
    for n, e in enumerate(events, 1):
        assert_valid("events", e, f"events.jsonl line {n} ({e.get('event')})")
    return events


def run_dvf(*args: str, timeout: float = 60) -> None:
    p = subprocess.run([*DVF, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"dvf {' '.join(args)} exited {p.returncode}: {p.stderr[-2000:]}"


# ---- the schemas themselves -----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["summary", "events", "pids"])
def test_each_schema_is_a_valid_draft_2020_12_schema(name):
    """Each file is a JSON Schema of draft 2020-12 (it says so, and the meta-schema accepts it)."""
    s = schema(name)
    assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(s)


# ---- summary.json of the in-process engine -----------------------------------------------------------


def test_dvf_experiment_writes_a_summary_that_matches_its_schema(tmp_path):
    """`dvf experiment` on grid B (4 algorithms x 2 trials, 900 ticks) writes a summary.json of the schema."""
    run_dvf("experiment", "--grid", "B", *SMALL, "--out", str(tmp_path))
    summary = read_summary(tmp_path)
    assert_valid("summary", summary, "dvf experiment's summary.json")
    assert summary["engine"] == "local" and len(summary["runs"]) == 8


def test_dvf_table_writes_a_summary_that_matches_its_schema(tmp_path):
    """`dvf table` on grid B writes a summary.json of the schema, with the oracle's bound of the grid."""
    run_dvf("table", "--grids", "B", *SMALL, "--out", str(tmp_path))
    summary = read_summary(tmp_path)
    assert_valid("summary", summary, "dvf table's summary.json")
    assert list(summary["oracle"]) == ["B"] and summary["oracle"]["B"]["method"] == "exhaustive"


def small_summary(tmp_path: Path) -> dict:
    """A summary.json written in process by dvf.results.write_summary (two runs of one cost series)."""
    import numpy as np

    cfg = ExperimentConfig(protocol=ProtocolConfig(learn_steps=3, eval_steps=2))
    cost = np.array([1.0, 2.0, 3.0, 0.5, 0.25])
    recs = [record("B", "dvf", t, cfg, cost) for t in range(2)]
    return json.loads(write_summary(tmp_path, cfg, recs, 0.5).read_text())


def test_the_summary_schema_rejects_a_broken_summary(tmp_path):
    """A missing field, an unknown field, a wrong type or an unknown algorithm each fail the check."""
    good = small_summary(tmp_path)
    assert errors("summary", good) == []
    breaks = {
        "missing run field": lambda d: d["runs"][0].pop("cost_series_sha256"),
        "missing top field": lambda d: d.pop("table"),
        "unknown top field": lambda d: d.update(extra_field=1),
        "unknown run field": lambda d: d["runs"][0].update(speed=3),
        "unknown learning field": lambda d: d["config"]["learning"].update(beta=0.5),
        "unknown algorithm": lambda d: d["config"].update(algorithms=["sarsa"]),
        "empty rule": lambda d: d["runs"][0].update(algorithm=""),
        "wrong type": lambda d: d["runs"][0].update(trial="0"),
        "zenoh fields on the local engine": lambda d: d.update(run_id="x"),
        "zenoh engine without its fields": lambda d: d.update(engine="zenoh"),
    }
    for what, brk in breaks.items():
        bad = copy.deepcopy(good)
        brk(bad)
        assert errors("summary", bad), f"the schema accepts a summary with a {what}"


# ---- events.jsonl and pids.json: what the code can write, and broken samples ----------------------------


def _str_constants(node: ast.AST) -> list[str]:
    """The string(s) an argument can be: a constant, or either branch of `a if c else b`."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, ast.IfExp):
        return _str_constants(node.body) + _str_constants(node.orelse)
    return []


def _calls(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            yield node


def written_event_kinds() -> set[str]:
    """Every event kind the code writes: the orchestrator's own (events.write) and the plant's and nodes' logs
    that it forwards (svc.log, hello), read from the source."""
    kinds: set[str] = set()
    for call in _calls(ROOT / "orchestrator" / "service.py"):
        f = call.func
        if f.attr == "write" and isinstance(f.value, ast.Attribute) and f.value.attr == "events" and call.args:
            kinds.update(_str_constants(call.args[0]))
    for pkg in ("dvf", "plant", "node_agent", "orchestrator"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for call in _calls(path):
                if call.func.attr in ("log", "hello") and len(call.args) >= 2:
                    kinds.update(_str_constants(call.args[1]))
    return kinds


def test_the_events_schema_knows_every_event_kind_the_code_writes():
    """The schema's event kinds are exactly those the orchestrator, the plant and the nodes can write."""
    known = set(schema("events")["properties"]["event"]["enum"])
    written = written_event_kinds()
    assert {"run", "cost", "bye", "done", "holding", "topology"} <= written  # the source is read at all
    assert written - known == set(), f"written but not in docs/schemas/events.schema.json: {sorted(written - known)}"
    assert known - written == set(), f"in the schema but never written: {sorted(known - written)}"
    assert set(schema("events")["$defs"]) >= {f"kind-{k}" for k in known}


GOOD_EVENTS = [
    {"time": 1.5, "event": "run", "run": "B-dvf-s0-t0", "grid": "B", "algorithm": "dvf", "trial": 0, "seed": 0,
     "learn_steps": 600, "eval_steps": 300, "digest": "a6874c60220531ef"},
    {"time": 1.5, "event": "join", "role": "node", "id": "D0", "instance": "18f365f66b31c59bf8cca86d"},
    {"time": 1.5, "event": "cost", "tick": 3, "cost": 1.25},
    {"time": 1.5, "event": "cost", "tick": 4, "cost": 1.25, "held": ["D1"]},
    {"time": 1.5, "event": "restore", "who": "orchestrator/orchestrator", "granted": 256, "ticks": 200},
    {"time": 1.5, "event": "restore", "who": "node/D2", "tick": 100, "checkpoint_tick": 100, "updates": 100,
     "q_sha256": "0" * 64},
    {"time": 1.5, "event": "bye", "who": "plant/plant", "tick": 900, "bad": {"spoof": 2},
     "tick_us": {"p50": 1.0, "p99": 2.0, "mean": 1.5}, "cpu_s": 1.0, "main_thread_cpu_s": 0.5,
     "start_cpu_s": None, "init_s": 2.0, "startup_s": None, "rss_mib": 200.0},
]


def test_the_events_schema_rejects_a_broken_event():
    """An unknown kind, a missing or unknown field, a plant's bye without its tick times each fail."""
    for e in GOOD_EVENTS:
        assert errors("events", e) == [], e
    run, _, cost, _, orch_restore, _, bye = GOOD_EVENTS
    broken = [
        {"time": 1.5, "event": "launched"},
        {**cost, "event": "costs"},
        {k: v for k, v in cost.items() if k != "cost"},
        {k: v for k, v in cost.items() if k != "time"},
        {**cost, "volts": 3.0},
        {**cost, "tick": -1},
        {**run, "algorithm": "sarsa"},
        {**orch_restore, "who": "plant/plant"},
        {k: v for k, v in bye.items() if k != "tick_us"},
        {**bye, "who": "router/router"},
    ]
    for e in broken:
        assert errors("events", e), f"the schema accepts {e}"


def pids_rows(tmp_path: Path, **kw) -> list[dict]:
    """The rows dvf up writes into pids.json for grid B (the process table, each with a pid), none started."""
    rows = process_table("B", ["--grid", "B", "--run-id", "B-dvf-s0-t0"], tmp_path, links="tcp", **kw)
    return [{**r, "pid": os.getpid()} for r in rows]


@pytest.mark.parametrize("kw", [{}, {"topology": "router", "per_process": 2}], ids=["mesh", "router-groups"])
def test_the_process_table_matches_the_pids_schema(tmp_path, kw):
    """The rows of a mesh, and of a router with node groups, are pids.json rows of the schema."""
    assert_valid("pids", pids_rows(tmp_path, **kw), f"the process table {kw}")


def test_the_pids_schema_rejects_a_broken_table(tmp_path):
    """No plant, two orchestrators, a row without its pid, an unknown field or role each fail the check."""
    rows = pids_rows(tmp_path)
    broken = {
        "no plant": [r for r in rows if r["role"] != "plant"],
        "two orchestrators": [rows[0], *rows],
        "a row without pid": [{k: v for k, v in rows[0].items() if k != "pid"}, *rows[1:]],
        "an unknown field": [{**rows[0], "host": "h"}, *rows[1:]],
        "an unknown role": [*rows, {**rows[-1], "role": "watcher"}],
        "a node without --id": [*rows[:-1], {**rows[-1], "argv": [a for a in rows[-1]["argv"] if a != "--id"]}],
    }
    for what, doc in broken.items():
        assert errors("pids", doc), f"the schema accepts a pids.json with {what}"


# ---- the fields the code writes into summary.json ------------------------------------------------------


def _dict_keys(node: ast.AST) -> set[str]:
    return {k.value for k in node.keys if isinstance(k, ast.Constant)} if isinstance(node, ast.Dict) else set()


def test_the_summary_schema_knows_every_field_the_code_writes():
    """summary.json's fields in dvf/results.py, the orchestrator's extras and RunRecord are the schema's."""
    s = schema("summary")
    tree = ast.parse((ROOT / "dvf" / "results.py").read_text())
    base = next(_dict_keys(n.value) for n in ast.walk(tree)
                if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", None) == "doc")
    assert base == set(s["required"])
    extras = {}
    for path in (ROOT / "orchestrator" / "service.py", ROOT / "dvf" / "cli" / "report.py"):
        for call in ast.walk(ast.parse(path.read_text())):
            if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "write_summary":
                for kw in call.keywords:
                    if kw.arg == "extra":
                        extras[path.name] = extras.get(path.name, set()) | _dict_keys(kw.value)
    zenoh = s["allOf"][0]["then"]["required"]
    assert extras["service.py"] == {"engine", *zenoh}, "the orchestrator's fields of summary.json"
    assert extras["report.py"] == {"oracle", "agents", "agent_faults", "agent_call_us"}, \
        "dvf table's and dvf experiment --agent's fields of summary.json"
    assert set(s["properties"]) == base | extras["service.py"] | extras["report.py"]
    assert s["$defs"]["run"]["required"] == [f.name for f in dataclasses.fields(RunRecord)]


# ---- a real distributed run -------------------------------------------------------------------------


@pytest.mark.distributed
def test_dvf_up_writes_a_summary_events_and_pids_that_match_their_schemas(tmp_path):
    """`dvf up --grid B` (exact recovery, so its start holds and rolls back; snapshots every 300 ticks) writes a
    summary.json, events.jsonl and pids.json that each match their schema."""
    out = tmp_path / "up"
    p = dvf_up(out, "--grid", "B", "--learn-steps", "600", "--eval-steps", "300", "--recovery", "exact",
               "--checkpoint-every", "300", timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    summary = read_summary(out)
    assert_valid("summary", summary, "dvf up's summary.json")
    assert summary["engine"] == "zenoh" and sorted(summary["nodes"]) == ["D0", "D1", "D2", "D3"]
    kinds = {e["event"] for e in assert_events_valid(out)}
    assert kinds >= {"run", "join", "ready", "hold", "holding", "rolled-back", "rollback", "phase", "cost",
                     "checkpoint", "bye", "done"}, sorted(kinds)
    pids = read_pids(out)
    assert_valid("pids", pids, "dvf up's pids.json")
    assert [r["role"] for r in pids] == ["orchestrator", "plant", "node", "node", "node", "node"]
