"""`dvf plant`, `dvf node` and `dvf orchestrator`: the three processes of a distributed run, one per host if need be.

`python -m plant`, `python -m node_agent` and `python -m orchestrator` start them through main() here, which
loads no other command: a process per node starts faster.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dvf import command
from dvf.config import RunConfig
from dvf.errors import UsageError
from dvf.roles import flags
from dvf.transport import TransportConfig
from plant.grid import load_grid


def cmd_plant(args: argparse.Namespace) -> int:
    """The plant process of a distributed run."""
    from plant.service import main

    rc = flags.run_config(args, load_agents=False)  # the plant runs no agent: their files need not be here
    return main(member_transport(args, rc, "plant", "plant"), rc)


def cmd_node(args: argparse.Namespace) -> int:
    """One distributor process of a distributed run."""
    from node_agent.service import main

    rc = flags.run_config(args, load_agents=False)
    names = node_ids(args.id)
    g = load_grid(rc.grid_file)
    for name in names:
        g.node_index(name)
    flags.agent_pairs([rc.agent_of(n) for n in names], g.distributors)  # only this host's agents must load
    return main(flags.member_transport(args, rc.run_id, g.distributors, "node", names[0]), rc, names)


def member_transport(args: argparse.Namespace, rc: RunConfig, role: str, ident: str) -> TransportConfig:
    """The transport config of the run's process `role/ident` (flags.member_transport with the run's grid)."""
    return flags.member_transport(args, rc.run_id, load_grid(rc.grid_file).distributors, role, ident)


def node_ids(arg: list[str]) -> list[str]:
    """The distributors of `--id D1 --id D2` or `--id D1,D2` in order; UsageError for an empty or repeated one."""
    names = [x.strip() for a in arg for x in a.split(",")]
    if not all(names) or len(set(names)) != len(names):
        raise UsageError(f"--id {','.join(names)}: give distinct distributor ids, e.g. --id D1 or --id D1,D2")
    return names


def cmd_orchestrator(args: argparse.Namespace) -> int:
    """The orchestrator process of a distributed run."""
    from orchestrator.service import main

    rc = flags.run_config(args, load_agents=False)
    return main(member_transport(args, rc, "orchestrator", "orchestrator"), rc, Path(args.out),
                progress=not args.quiet)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the three role commands."""
    p = flags.add_command(
        sub, "orchestrator", "the orchestrator process of a distributed run",
        "The orchestrator of one distributed run: it waits until the plant and every distributor's process "
        "are linked, starts the run, follows it tick by tick and writes the run's record into --out: "
        "summary.json (the result) and events.jsonl (one line per join, leave, phase, cost and fault). "
        "dvf up starts it with the others; start it alone to run the processes on several hosts "
        "(docs/distributed.md).",
        ["dvf orchestrator --grid B --listen tcp/0.0.0.0:7447 --out runs/b",
         "dvf orchestrator --grid B --mode client --connect tcp/ROUTER:7447 --quiet"])
    flags.add_run(p)
    flags.add_transport(p)
    flags.add_out(p, "DIR", "directory for summary.json and events.jsonl (default runs/up)", default="runs/up")
    flags.add_quiet(p)
    p.set_defaults(func=cmd_orchestrator, end_process=True)

    p = flags.add_command(
        sub, "plant", "the plant process of a distributed run",
        "The plant of one distributed run: the simulated DC grid. Each tick it applies the distributors' "
        "resistor requests, solves the circuit, and publishes each distributor's observation, the rewards and "
        "the tick's cost. It writes no file of its own (its checkpoints go to --checkpoint-dir); the "
        "orchestrator keeps the record.",
        ["dvf plant --grid B --connect tcp/HOST1:7447"])
    flags.add_run(p)
    flags.add_transport(p)
    p.set_defaults(func=cmd_plant, end_process=True)

    p = flags.add_command(
        sub, "node", "one distributor process of a distributed run",
        "One distributor's learner (or several, sharing one process and session: --id D1,D2): each tick it "
        "reads its observation and its neighbours' values, chooses its lines' resistor settings and learns. "
        "It writes no file of its own (its table's checkpoints go to --checkpoint-dir).",
        ["dvf node --id D0 --grid B --connect tcp/HOST1:7447",
         "dvf node --id D0,D1 --grid B --connect tcp/HOST1:7447"])
    p.add_argument("--id", required=True, action="append",
                   help="distributor id, e.g. D2; several (--id D1,D2 or repeated) run in one process on one session")
    flags.add_run(p)
    flags.add_transport(p)
    p.set_defaults(func=cmd_node, end_process=True)


def main(role: str, argv: list[str] | None = None) -> int:
    """`python -m ROLE_PACKAGE ARGS` = `dvf ROLE ARGS`, with only the role commands loaded."""
    ap = argparse.ArgumentParser(prog="dvf")
    register(ap.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    return command.run(ap, [role, *(sys.argv[1:] if argv is None else argv)])
