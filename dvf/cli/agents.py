"""`dvf agents` lists the agents to be found; `dvf check-agent NAME` checks that one keeps the protocol.

check-agent is in the spirit of PettingZoo's api_test: short in-process runs of the agent on every
distributor of a grid (dvf/engine/agents.py), each property a line `ok` or `FAIL` with its reason:
it loads, answers in range, gives the same run for the same seed, saves a state that checkpoints
take, continues a run from that state exactly, and gives the same run in another process. A bad
agent is FAIL lines and exit code 1, never a traceback (docs/agents.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from dvf.errors import UsageError
from dvf.roles import flags

CHECKS = ("loads", "answers", "deterministic", "state", "round trip", "processes")
DEFAULT_TICKS = 3000  # two thirds learn, one third evaluates: every phase, several episodes, in seconds
MIN_TICKS = 8


@dataclass(frozen=True)
class Check:
    """One property of the agent: its name, whether it holds, the reason (and further lines, e.g. faults)."""

    name: str
    ok: bool
    detail: str
    more: tuple[str, ...] = ()


# ---- dvf agents -----------------------------------------------------------------------------------------------


def cmd_agents(args: argparse.Namespace) -> int:
    """List every agent the registry finds: built-ins, entry points, classes in agent files."""
    from node_agent import registry

    dirs = [Path(d) for d in args.dir]
    for d in dirs:
        if not d.is_dir():
            raise UsageError(f"--dir {d}: no such directory; give a directory of agent .py files")
    found = registry.list_agents(dirs)
    if args.json:
        print(json.dumps([asdict(a) for a in found]))
        return 0
    w_name = max(len(a.name) for a in found)
    w_kind = max(len(a.kind) for a in found)
    for a in found:
        print(f"{a.name:<{w_name}}  {a.kind:<{w_kind}}  {a.doc}".rstrip())
    return 0


# ---- dvf check-agent ------------------------------------------------------------------------------------------


def _config(args: argparse.Namespace):
    """(grid, experiment config) of a check: --ticks split two thirds learning, a third evaluation; --set last."""
    from dvf.config import PAPER, load_experiment
    from plant.grid import load_grid

    if args.ticks < MIN_TICKS:
        raise UsageError(f"--ticks {args.ticks}: give at least {MIN_TICKS} (a learning and an evaluation phase)")
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed}: give a seed >= 0")
    if args.tick_timeout <= 0:
        raise UsageError(f"--tick-timeout {args.tick_timeout}: give a positive number of seconds")
    grid = load_grid(args.grid)
    learn = args.ticks * 2 // 3
    base = load_experiment(PAPER)
    over = [f"protocol.learn_steps={learn}", f"protocol.eval_steps={args.ticks - learn}",
            f"protocol.seed={args.seed}",
            # several episodes even in a short check, so that resets are exercised
            f"protocol.episode_steps={min(base.protocol.episode_steps, max(1, args.ticks // 4))}"]
    return grid, load_experiment(PAPER, over + list(args.set or []))


def _user_error(e: Exception) -> str:
    """An exception of the agent's code (or a registry error) as the one line check-agent prints."""
    from dvf.errors import DvfError

    return str(e) if isinstance(e, DvfError) else f"{type(e).__name__}: {e}"


def _check_loads(name: str, grid, cfg) -> Check:
    """The agent constructs for every distributor of the grid (through the registry, as a run makes it)."""
    from dvf.engine.agents import AgentRun

    try:
        run = AgentRun(grid, cfg, 0, lambda _d: name)
        kinds = {(type(h.agent).__name__, h.needs_neighbours, h.needs_global_reward) for h in run.hosts}
    except Exception as e:  # noqa: BLE001 - the registry's one line, or the user's constructor
        return Check("loads", False, _user_error(e))
    what = "; ".join(f"{cls} (needs_neighbours {nb}, needs_global_reward {gr})" for cls, nb, gr in sorted(kinds))
    return Check("loads", True, f"{what} constructs for each of {', '.join(grid.distributors)}")


def _checkpoint_trip(arrays: dict, meta: dict, where: Path) -> tuple[dict, dict]:
    """Arrays and meta written as a node's checkpoint file and read back (what a restarted node loads)."""
    from dvf import checkpoint

    checkpoint.save(where, arrays, meta)
    got, meta_back = checkpoint.load(where)
    return got, meta_back


def _run(name: str, grid, cfg, tick_timeout_s: float, reload_at: int | None = None):
    """(run, None) of one in-process run of the agent on every distributor, or (run or None, the error line).

    At tick `reload_at` every agent is replaced by a fresh one loaded from the old one's state through a
    checkpoint file, as a restarted node loads it.
    """
    from dvf.engine.agents import AgentRun

    try:
        run = AgentRun(grid, cfg, 0, lambda _d: name, tick_timeout_s, "continue")
        if reload_at is not None:
            while run.tick < reload_at:
                run.step()
            with tempfile.TemporaryDirectory(prefix="dvf-check-agent-") as tmp:
                for h in run.hosts:
                    arrays, meta = _checkpoint_trip(*h.state_arrays(), Path(tmp) / f"{h.spec.name}.ckpt")
                    before = h.state_sha256()
                    h.reset()
                    h.load_state(arrays, meta)
                    if h.state_sha256() != before:
                        return run, (f"{h.spec.name}: after load_state_dict(state_dict()) the agent's state_dict() "
                                     f"differs from the one saved")
        run.run()
    except Exception as e:  # noqa: BLE001 - whatever the agent's code raises outside the host's containment
        return None, _user_error(e)
    return run, None


def _first_difference(a, b, start: int = 0) -> str | None:
    """Where two runs first part from tick `start` on: an action, a value or a tick's cost; None if nowhere."""
    names = a.grid.distributors
    for t in range(start, len(a.actions)):
        for what, xs, ys in (("action", a.actions[t], b.actions[t]), ("value", a.values[t], b.values[t])):
            for d, x, y in zip(names, xs, ys, strict=True):
                if x != y:
                    return f"{d}'s {what} at tick {t} is {x!r} in one run and {y!r} in the other"
        if t < len(a.cost) and a.cost[t].tobytes() != b.cost[t].tobytes():
            return f"the cost of tick {t} is {a.cost[t]!r} in one run and {b.cost[t]!r} in the other"
    return None


def _digests(run) -> list[str] | None:
    """Each host's state digest at the end of a run; None if a state_dict cannot be taken (check `state` says why)."""
    try:
        return [h.state_sha256() for h in run.hosts]
    except Exception:  # noqa: BLE001 - the user's state_dict; the state check names the cause
        return None


def _check_answers(run) -> Check:
    """No agent was put out: every act() in range, every value() finite within the bound, every call in time."""
    faults = [f.rpartition("; ")[0] or f for f in run.faults()]  # the hold-or-stop clause is the run's, not ours
    spec, tl = run.hosts[0].spec, run.timeline
    if faults:
        n = len(run.hosts)
        return Check("answers", False, f"{len(faults)} of {n} distributors put out: {faults[0]}", tuple(faults[1:]))
    return Check("answers", True, f"{tl.total} ticks of grid {run.grid.name} ({tl.protocol.learn_steps} learning, "
                                  f"{tl.protocol.eval_steps} evaluation): actions in range, values finite within "
                                  f"+-{spec.max_value:.6g}, calls within {run.hosts[0].tick_timeout_s:g} s")


def _run_difference(a, b, digests_a: list[str] | None, digests_b: list[str] | None) -> str | None:
    """Where two runs part: an action, a value, a cost, else a final state (digests None: not taken); None: nowhere."""
    diff = _first_difference(a, b)
    if diff is None and digests_a is not None and digests_b is not None and digests_a != digests_b:
        d = next(n for n, x, y in zip(a.grid.distributors, digests_a, digests_b, strict=True) if x != y)
        diff = f"{d}'s final state_dict differs between the runs"
    return diff


def _check_deterministic(a, b, seed: int) -> Check:
    """Two runs of the same seed give the same actions, values, costs and final states."""
    diff = _run_difference(a, b, _digests(a), _digests(b))
    if diff is not None:
        return Check("deterministic", False, f"two runs of seed {seed}: {diff}; draw randomness only from Draws "
                                             f"(never Python's random, numpy's global random or the clock)")
    return Check("deterministic", True, f"two runs of seed {seed}: the same actions, values, costs and final states")


def _check_state(run, where: Path) -> Check:
    """Every agent's final state_dict splits into arrays and plain values that JSON, msgpack and checkpoints take."""
    import msgpack

    from node_agent.host import split_state

    n_arrays = n_plain = 0
    for h in run.hosts:
        try:
            arrays, plain = split_state(h.agent.state_dict())
            json.dumps(plain, allow_nan=False)
            msgpack.packb(plain)
            _checkpoint_trip(*h.state_arrays(), where / f"{h.spec.name}.ckpt")
        except Exception as e:  # noqa: BLE001 - the user's state_dict, or what it holds
            return Check("state", False, f"{h.spec.name}: {_user_error(e)}; state_dict() must hold numpy arrays of "
                                         f"numbers and plain JSON values (str, int, float, bool, None, lists, dicts)")
        n_arrays, n_plain = n_arrays + len(arrays), n_plain + len(plain)
    return Check("state", True, f"state_dict(): {n_arrays} arrays and {n_plain} plain values over "
                                f"{len(run.hosts)} distributors; JSON, msgpack and a checkpoint file take them")


def _check_round_trip(a, c, error: str | None, at: int, deterministic: bool, saves: bool) -> Check:
    """A run whose agents are reloaded from their state at tick `at` goes on as the run straight through."""
    if not deterministic:
        return Check("round trip", False, "not judged: two runs of the same seed already differ (deterministic)")
    if not saves:
        return Check("round trip", False, "not judged: the state_dict cannot be saved (state)")
    if error is None and c is not None:
        diff = _first_difference(a, c, at)
        error = None if diff is None else f"after the reload {diff}"
    if error is not None:
        return Check("round trip", False, f"state reloaded at tick {at}: {error}; state_dict() must hold "
                                          f"everything that shapes later calls")
    return Check("round trip", True, f"every agent replaced at tick {at} by a fresh one loaded from its state "
                                     f"through a checkpoint file: the same actions, values and costs to the end")


def _timings(run) -> dict[str, dict]:
    """Calls and mean µs per call of value, act and learn, over the distributors of one run."""
    out = {}
    for m in ("value", "act", "learn"):
        n = sum(h.calls[m][0] for h in run.hosts)
        s = sum(h.calls[m][1] for h in run.hosts)
        out[m] = {"calls": n, "mean_us": round(1e6 * s / n, 2) if n else None}
    return out


# ---- the same run in another process ------------------------------------------------------------------------

PROCESS_DEADLINE_S = 60.0  # beyond 10x the first run's time: start-up, imports and the grid's load


@dataclass(frozen=True)
class _Trace:
    """A run in another process as _first_difference reads a run: its grid, actions, values and costs."""

    grid: object
    actions: list
    values: list
    cost: object  # float64 array, as AgentRun.cost


def _trace_doc(run) -> dict:
    """A run's actions, values, costs (floats round-trip through JSON exactly) and final state digests."""
    return {"actions": run.actions, "values": run.values, "cost": [float(c) for c in run.cost],
            "digests": _digests(run)}


def trace_main() -> None:
    """The child of the `processes` check: one run of the agent from the JSON on stdin, its trace on stdout."""
    job = json.load(sys.stdin)
    try:
        grid, cfg = _config(argparse.Namespace(**job["args"]))
        run, err = _run(job["name"], grid, cfg, job["args"]["tick_timeout"])
        doc = {"error": err} if err else _trace_doc(run)
    except Exception as e:  # noqa: BLE001 - reported by the parent as the check's reason
        doc = {"error": _user_error(e)}
    sys.stdout.write(json.dumps(doc))


def _other_hash_seed() -> str:
    """A PYTHONHASHSEED other than this process's: set and dict-of-set orders then differ, as between nodes."""
    mine = os.environ.get("PYTHONHASHSEED", "random")
    return "2" if mine == "1" else "1"


def _check_processes(a, args: argparse.Namespace, name: str, run_s: float) -> Check:
    """The same run in a fresh process with another PYTHONHASHSEED gives the same actions, values, costs, states."""
    import numpy as np

    seed = _other_hash_seed()
    job = {"name": name, "args": {k: getattr(args, k) for k in ("grid", "ticks", "seed", "tick_timeout", "set")}}
    deadline = PROCESS_DEADLINE_S + 10 * run_s
    try:
        p = subprocess.run([sys.executable, "-c", "from dvf.cli.agents import trace_main; trace_main()"],
                           input=json.dumps(job), capture_output=True, text=True, timeout=deadline,
                           env={**os.environ, "PYTHONHASHSEED": seed}, cwd=os.getcwd())
        doc = json.loads(p.stdout) if p.returncode == 0 else {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    except subprocess.TimeoutExpired:
        doc = {"error": f"it did not finish within {deadline:.0f} s"}
    except json.JSONDecodeError:
        doc = {"error": "it printed no trace (does the agent's module print to standard output when imported?)"}
    if "error" in doc:
        return Check("processes", False, f"not judged: the run in another process failed: {doc['error']}")
    b = _Trace(a.grid, doc["actions"], doc["values"], np.asarray(doc["cost"], dtype=np.float64))
    diff = _run_difference(a, b, _digests(a), doc["digests"])
    if diff is not None:
        return Check("processes", False, f"a run in another process (PYTHONHASHSEED={seed}): {diff}; a node is a "
                                         f"process of its own: iterate over spec.neighbours or sorted names, never "
                                         f"over a set, and hash nothing with hash()")
    return Check("processes", True, f"a run in another process (PYTHONHASHSEED={seed}): the same actions, values, "
                                    f"costs and final states, as the node processes of a run must give")


def check_agent(name: str, grid, cfg, tick_timeout_s: float,
                args: argparse.Namespace | None = None) -> tuple[list[Check], dict[str, dict] | None]:
    """Every check of an agent on a grid, in order, and the timings of its calls (None if it never ran).

    args: the command's flags, for the `processes` check's run in another process (None: that check is left out).
    """
    loads = _check_loads(name, grid, cfg)
    if not loads.ok:
        return [loads], None
    t0 = time.perf_counter()
    a, err_a = _run(name, grid, cfg, tick_timeout_s)
    run_s = time.perf_counter() - t0
    if a is None:
        return [loads, Check("answers", False, err_a)], None
    b, err_b = _run(name, grid, cfg, tick_timeout_s)
    at = a.timeline.total // 2
    c, err_c = _run(name, grid, cfg, tick_timeout_s, reload_at=at)
    det = _check_deterministic(a, b, cfg.protocol.seed) if b is not None else Check("deterministic", False, err_b)
    with tempfile.TemporaryDirectory(prefix="dvf-check-agent-") as tmp:
        state = _check_state(a, Path(tmp))
    checks = [loads, _check_answers(a), det, state, _check_round_trip(a, c, err_c, at, det.ok, state.ok)]
    if args is not None:
        checks.append(_check_processes(a, args, name, run_s) if det.ok else
                      Check("processes", False, "not judged: two runs in this process already differ (deterministic)"))
    return checks, _timings(a)


def cmd_check_agent(args: argparse.Namespace) -> int:
    """Run the conformance checks of one agent; exit 0 if all pass, 1 if any fails."""
    grid, cfg = _config(args)
    checks, timings = check_agent(args.name, grid, cfg, args.tick_timeout, args)
    passed = all(c.ok for c in checks) and len(checks) == len(CHECKS)
    if args.json:
        print(json.dumps({"agent": args.name, "grid": grid.name, "ticks": cfg.protocol.total_steps,
                          "seed": cfg.protocol.seed, "ok": passed, "checks": [asdict(c) for c in checks],
                          "calls": timings}))
        return 0 if passed else 1
    width = max(len(n) for n in CHECKS)
    for c in checks:
        print(f"{'ok' if c.ok else 'FAIL':<4}  {c.name:<{width}}  {c.detail}")
        for line in c.more:
            print(f"{'':<4}  {'':<{width}}  {line}")
    if timings is not None:
        per = ", ".join(f"{m} {t['mean_us']:.1f}" if t["mean_us"] is not None else f"{m} -" for m, t in timings.items())
        print(f"{'':<4}  {'µs/call':<{width}}  {per} (mean over {len(grid.distributors)} distributors, one run)")
    failed = sum(not c.ok for c in checks)
    print(f"{args.name}: all {len(CHECKS)} checks pass" if passed else
          f"{args.name}: {failed} check{'s' * (failed > 1)} FAIL"
          f"{'' if len(checks) == len(CHECKS) else ' (the rest not run)'}")
    return 0 if passed else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf agents` and `dvf check-agent`."""
    p = flags.add_command(
        sub, "agents", "list the agents --agent can name",
        "Lists every agent --agent can name: the four built-in rules, those installed packages declare "
        "(entry points, group dvf.agents), and the agent classes in the .py files of examples/agents and of "
        "each --dir, read without running them. One line each: the name as --agent takes it, where it "
        "comes from, the first line of its docstring (--json: as one JSON document). It writes no file.",
        ["dvf agents", "dvf agents --dir examples/agents --json"])
    p.add_argument("--dir", action="append", default=[], metavar="DIR",
                   help="also list the agent classes in DIR/*.py (repeatable)")
    flags.add_json(p)
    p.set_defaults(func=cmd_agents)

    p = flags.add_command(
        sub, "check-agent", "check that an agent keeps the protocol",
        "Checks one agent against the protocol with short in-process runs of it on every distributor of a "
        "grid: it loads and constructs for each; every action is in range, every value finite within the "
        "bound and every call within --tick-timeout; the same seed gives the same run; its state_dict() is "
        "what a checkpoint takes; and a run whose agents are reloaded from their state halfway goes on "
        "exactly as one straight through, and so does the same run in a fresh process with another "
        "PYTHONHASHSEED (as each node is). It prints a line ok or FAIL for each, with the reason, and the "
        "mean time of a value, act and learn call (--json: as one JSON document); exit code 0 if all pass, "
        "1 if any fails. It writes no file.",
        ["dvf check-agent examples/agents/sarsa.py:Sarsa",
         "dvf check-agent dvf --grid D --ticks 1200 --seed 3 --json"])
    p.add_argument("name", metavar="NAME", help="the agent: global, local, dreward, dvf, module:Class, "
                   "path/to/file.py:Class or a name `dvf agents` lists")
    p.add_argument("--grid", default="B", help=flags.GRID_HELP + " (default B)")
    p.add_argument("--ticks", type=int, default=DEFAULT_TICKS,
                   help=f"ticks of each run, two thirds learning and a third evaluation (default {DEFAULT_TICKS})")
    p.add_argument("--seed", type=int, default=0, help="the runs' seed (default 0)")
    p.add_argument("--tick-timeout", dest="tick_timeout", type=float, default=5.0,
                   help="seconds one call may take before the agent is out, as in a run (default 5)")
    p.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. --set learning.gamma=0.9 (repeatable)")
    flags.add_json(p)
    p.set_defaults(func=cmd_check_agent)
