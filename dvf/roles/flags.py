"""Flag groups that several commands share, and the configs they build (protocol, run, transport)."""

from __future__ import annotations

import argparse
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

from dvf import wire
from dvf.config import (
    AGENT_FAULT_MODES,
    PAPER,
    ExperimentConfig,
    RunConfig,
    check_algorithm,
    load_experiment,
    start_timeout_s,
)
from dvf.errors import UsageError
from dvf.transport import TransportConfig, member_zid, member_zids
from plant.grid import load_grid

GRID_HELP = "grid name (A, B, C, D) or path to a grid TOML"
# Ticks between checkpoints: what a kill -9 may cost to replay; no measurable loss of ticks/s (docs/faults.md).
CHECKPOINT_EVERY = 1000
RECOVERY_MODES = ("continue", "exact")
# The one rule for --workers on every command (dvf.engine.experiment.default_workers applies it).
WORKERS_HELP = "worker processes (default: one per core, at most 8)"
CLUSTER_HELP = ("run on a Dask cluster: tcp://HOST:PORT (a running `dask scheduler`) or local:N (N Dask workers "
                "on this machine); the same results as the local pool (default: the local pool of --workers; "
                "needs pip install 'dvf[cluster]')")
QUIET_HELP = "no progress bar or step lines; the result lines only"
JSON_HELP = "print the result as one JSON document on standard output (for scripts)"


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Fills a one-line text (the description) to the terminal's width; keeps the lines of others (examples)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if "\n" in text:
            return super()._fill_text(text, width, indent)
        return textwrap.fill(" ".join(text.split()), width, initial_indent=indent, subsequent_indent=indent)


def add_command(sub: argparse._SubParsersAction, name: str, help: str, description: str,  # noqa: A002
                examples: list[str]) -> argparse.ArgumentParser:
    """A subcommand whose --help has a description and 1-2 example lines.

    `description` is one paragraph: what the command does, what it writes. The examples go in an
    "examples:" epilog, one command line each; tests/test_help.py checks that each parses.
    """
    if not 1 <= len(examples) <= 2:
        raise ValueError(f"{name}: give one or two examples")
    epilog = "examples:\n" + "\n".join(f"  {e}" for e in examples)
    return sub.add_parser(name, help=help, description=" ".join(description.split()), epilog=epilog,
                          formatter_class=HelpFormatter)


def add_out(p: argparse.ArgumentParser, kind: str, help: str, default: str | None = None,  # noqa: A002
            required: bool = False, container=None) -> None:
    """--out DIR (the command writes a directory) or --out FILE (it writes one file)."""
    if kind not in ("DIR", "FILE"):
        raise ValueError(f"--out {kind}: use DIR or FILE")
    where = container if container is not None else p
    where.add_argument("--out", metavar=kind, default=default, required=required, help=help)


def add_workers(p: argparse.ArgumentParser) -> None:
    """--workers N, the same default and help on every command."""
    p.add_argument("--workers", type=int, default=None, metavar="N", help=WORKERS_HELP)


def workers(args: argparse.Namespace) -> int:
    """The --workers of a command: the one rule (one per core, at most 8) when not given; UsageError below 1."""
    if args.workers is None:
        from dvf.engine.experiment import default_workers  # the engine loads only for the commands that run it

        return default_workers()
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: give at least 1")
    return args.workers


def add_cluster(p: argparse.ArgumentParser) -> None:
    """--cluster ADDRESS, the same on every command that runs a sweep (dvf table, experiment, study)."""
    p.add_argument("--cluster", metavar="ADDRESS", default=None, help=CLUSTER_HELP)


def cluster(args: argparse.Namespace):
    """The --cluster of a command as a context manager giving a connected Cluster, or None for the local pool.

    Checks the value (and that --workers is not given too) at once; connects on entering, so a command
    enters it before it writes anything.
    """
    from dvf.engine.cluster import open_cluster  # Dask itself loads only on entering, and only for --cluster

    return open_cluster(args.cluster, args.workers is not None)


def add_quiet(p: argparse.ArgumentParser) -> None:
    """--quiet: no progress bar (and no step lines)."""
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)


def add_json(p: argparse.ArgumentParser) -> None:
    """--json: the result as JSON on standard output."""
    p.add_argument("--json", action="store_true", help=JSON_HELP)


class DeprecatedAlias(argparse.Action):
    """An old spelling kept hidden for one release: stores into the new flag's dest, says so on stderr."""

    def __init__(self, option_strings, dest, new: str = "", why: str = "", **kw) -> None:
        self.new, self.why = new, why
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        """Store the value under the new flag's name and print the one-line note."""
        why = f" ({self.why})" if self.why else ""
        print(f"{parser.prog}: note: {option_string} is now {self.new}{why}; {option_string} goes in a later "
              f"release", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_protocol(p: argparse.ArgumentParser, trials: bool = True) -> None:
    """--config, --seed, [--trials], --learn-steps, --eval-steps, --episode-steps, --set."""
    p.add_argument("--config", type=Path, default=None,
                   help="experiment TOML (default configs/experiments/paper.toml)")
    p.add_argument("--seed", type=int, help="root seed of all random draws (default from config: 0)")
    if trials:
        p.add_argument("--trials", type=int, help="trials per grid and algorithm (default 10)")
    p.add_argument("--learn-steps", dest="learn_steps", type=int, help="learning ticks (default 60000)")
    p.add_argument("--eval-steps", dest="eval_steps", type=int, help="evaluation ticks (default 60000)")
    p.add_argument("--episode-steps", dest="episode_steps", type=int, help="ticks per episode (default 300)")
    p.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. --set learning.gamma=0.9 (repeatable)")


def experiment_config(args: argparse.Namespace) -> ExperimentConfig:
    """The experiment of --config (default: the paper's) with the protocol flags and --set applied."""
    if getattr(args, "config", None) is None:
        args.config = PAPER
    over = list(args.set or [])
    for flag, key in (("learn_steps", "protocol.learn_steps"), ("eval_steps", "protocol.eval_steps"),
                      ("seed", "protocol.seed"), ("trials", "protocol.trials"),
                      ("episode_steps", "protocol.episode_steps")):
        val = getattr(args, flag, None)
        if val is not None:
            over.append(f"{key}={val}")
    if getattr(args, "algorithms", None):
        over.append(f"algorithms={args.algorithms}")
    return load_experiment(args.config, over)


def add_run(p: argparse.ArgumentParser, grid: bool = True) -> None:
    """The flags every process of one distributed run is started with.

    grid False: all but --grid, which the caller adds (dvf up: --grid or --resume).
    """
    if grid:
        p.add_argument("--grid", required=True, help=GRID_HELP)
    p.add_argument("--algorithm", default="dvf", help="global, local, dreward or dvf (default dvf)")
    p.add_argument("--trial", type=int, default=0, help="trial index: selects the random streams (default 0)")
    add_protocol(p, trials=False)
    p.add_argument("--run-id", dest="run_id", help="key prefix dvf/<run-id>/ (default GRID-ALGORITHM-sSEED-tTRIAL)")
    p.add_argument("--tick-timeout", dest="tick_timeout", type=float, default=5.0,
                   help="seconds a tick waits for a missing message before treating its sender as holding (default 5)")
    p.add_argument("--start-timeout", dest="start_timeout", type=float, default=None,
                   help="seconds the orchestrator waits for every process to be ready (default 60 plus 0.5 per "
                   "process of the grid: 93 s for 64 distributors)")
    p.add_argument("--checkpoint-dir", dest="checkpoint_dir", metavar="DIR",
                   help="checkpoint directory; a node restores its table from it on start (dvf up: OUT/checkpoints)")
    p.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=CHECKPOINT_EVERY,
                   help=f"ticks between checkpoints when there is a --checkpoint-dir (dvf up always has one); "
                        f"0 = only when the process stops (default {CHECKPOINT_EVERY})")
    p.add_argument("--recovery", default="continue", choices=RECOVERY_MODES,
                   help="after a process dies: continue (it rejoins where the run is) or exact (every process rolls "
                        "back to the last common checkpoint and replays: the same result as a run with no fault; "
                        "needs --checkpoint-every > 0) (default continue)")
    add_agent_flags(p)


def add_agent_flags(p: argparse.ArgumentParser) -> None:
    """--agent NAME | D3=NAME (repeatable) and --on-agent-fault: a user's learning rule on some distributors."""
    p.add_argument("--agent", action="append", default=[], metavar="NAME|D3=NAME",
                   help="the learning rule of every distributor (NAME) or of one (D3=NAME), instead of --algorithm: "
                        "global, local, dreward, dvf, module:Class, path/to/file.py:Class or a name `dvf agents` "
                        "lists (repeatable; docs/agents.md)")
    p.add_argument("--on-agent-fault", dest="on_agent_fault", default="continue", choices=AGENT_FAULT_MODES,
                   help="when an agent raises, answers out of range or overruns the tick timeout: continue (its "
                        "distributor holds its lines from then on) or stop (the run ends, naming it) "
                        "(default continue)")


def agent_pairs(values: list[str], distributors: tuple[str, ...], load: bool = True) -> tuple[tuple[str, str], ...]:
    """--agent values as (distributor or "*", agent) pairs, each agent loadable; UsageError (one line) if not.

    load False: names only (the plant and the orchestrator, which may run on a host without the agents' files).
    """
    from node_agent import registry  # the agents load only for a run that names one

    out: dict[str, str] = {}
    for v in values:
        d, eq, name = v.partition("=")
        d, name = (d, name) if eq else ("*", v)
        if d != "*" and d not in distributors:
            raise UsageError(f"--agent {v}: the grid has no distributor {d!r} (it has {', '.join(distributors[:8])}"
                             f"{', ...' if len(distributors) > 8 else ''})")
        if not name:
            raise UsageError(f"--agent {v}: name an agent after '='")
        if load and not registry.is_builtin(name):
            try:
                registry.load_class(name)
            except registry.AgentError as e:
                raise UsageError(str(e)) from None
        out[d] = name
    return tuple(sorted(out.items()))


def run_config(args: argparse.Namespace, load_agents: bool = True) -> RunConfig:
    """The run config of the run flags, every value checked; UsageError (one line) for a bad one.

    load_agents False: --agent's names are taken without loading them (a process that runs no agent).
    """
    check_algorithm(args.algorithm)
    grid = load_grid(args.grid)
    cfg = experiment_config(args)
    if args.trial < 0:
        raise UsageError("--trial must be >= 0")
    if args.checkpoint_every < 0:
        raise UsageError("--checkpoint-every must be >= 0")
    if args.recovery == "exact" and args.checkpoint_every == 0:
        raise UsageError("--recovery exact rolls back to periodic checkpoints: give --checkpoint-every > 0")
    rc = RunConfig.of(grid, args.algorithm, args.trial, cfg, args.run_id, tick_timeout_s=args.tick_timeout,
                      start_timeout_s=(start_timeout_s(grid.n_dist) if args.start_timeout is None
                                       else args.start_timeout), checkpoint_dir=args.checkpoint_dir,
                      checkpoint_every=args.checkpoint_every, recovery=args.recovery,
                      agents=agent_pairs(getattr(args, "agent", []), grid.distributors, load_agents),
                      on_agent_fault=getattr(args, "on_agent_fault", "continue"))
    check_run_id(rc.run_id)
    return rc


def check_run_id(run_id: str) -> str:
    """The run id if it can be a key prefix, else UsageError naming the characters to avoid."""
    try:
        wire.Keys(run_id)
    except wire.WireError as e:
        raise UsageError(f"--run-id: {e}") from None
    return run_id


def common_argv(args: argparse.Namespace) -> list[str]:
    """The run flags, as a command line that every process of `dvf up` is started with."""
    out = ["--grid", str(args.grid), "--algorithm", args.algorithm, "--trial", str(args.trial)]
    for flag, val in (("--config", args.config), ("--seed", args.seed), ("--learn-steps", args.learn_steps),
                      ("--eval-steps", args.eval_steps), ("--episode-steps", args.episode_steps),
                      ("--run-id", args.run_id), ("--tick-timeout", args.tick_timeout),
                      ("--start-timeout", args.start_timeout), ("--checkpoint-dir", args.checkpoint_dir),
                      ("--checkpoint-every", args.checkpoint_every), ("--recovery", args.recovery)):
        if val is not None:
            out += [flag, str(val)]
    for s in args.set or []:
        out += ["--set", s]
    for a in getattr(args, "agent", []):
        out += ["--agent", a]
    if getattr(args, "on_agent_fault", "continue") != "continue":
        out += ["--on-agent-fault", args.on_agent_fault]
    return out


def add_transport(p: argparse.ArgumentParser, mode: str = "peer") -> None:
    """How a process joins the Zenoh network."""
    p.add_argument("--mode", default=mode, choices=("peer", "client", "router"), help=f"zenoh mode (default {mode})")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    p.add_argument("--lease-ms", dest="lease_ms", type=int, default=1000,
                   help="zenoh lease in ms: how soon others notice this process gone (default 1000)")
    p.add_argument("--connect-timeout", dest="connect_timeout", type=float, default=10.0,
                   help="seconds to wait for a --connect endpoint to answer (default 10)")
    p.add_argument("--zenoh-config", dest="zenoh_config", help="zenoh JSON5 file applied first (TLS, ACL, users)")
    p.add_argument("--health-file", dest="health_file", metavar="PATH",
                   help="touch PATH every second while connected (for `python -m dvf.health PATH`)")


def transport_config(args: argparse.Namespace) -> TransportConfig:
    """The transport config of the transport flags."""
    return TransportConfig(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect),
                           lease_ms=args.lease_ms, connect_timeout_s=args.connect_timeout,
                           config_file=args.zenoh_config, health_file=args.health_file)


def member_transport(args: argparse.Namespace, run_id: str, distributors: tuple[str, ...], role: str,
                     ident: str) -> TransportConfig:
    """The transport config of process `role/ident` of a run: the transport flags, its member id, the members."""
    return replace(transport_config(args), zid=member_zid(run_id, role, ident),
                   members=member_zids(run_id, distributors))
