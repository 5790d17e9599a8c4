"""`dvf router`: a Zenoh router in a Python session, for client-mode deployments (compose, many hosts)."""

from __future__ import annotations

import argparse
import threading
from dataclasses import replace

from dvf.errors import UsageError
from dvf.health import Heartbeat
from dvf.roles import flags
from dvf.signals import Stop, install_signal_handlers
from dvf.transport import TransportConfig, open_session
from plant.grid import load_grid


def main(tc: TransportConfig) -> int:
    """Route for the clients of a grid until SIGTERM/SIGINT; returns an exit code.

    With tc.members (`--run-id` and `--grid`), only the run's own processes can slow what it routes to them.
    """
    install_signal_handlers()
    # A config file (TLS, users, ACL) brings its own endpoints; otherwise listen on 7447.
    listen = tc.listen or (() if tc.config_file else ("tcp/0.0.0.0:7447",))
    # Zenoh's own threads (zenoh_runtime None): a router of many links is no 2-core tick's process.
    session = open_session(replace(tc, mode="router", listen=listen, zenoh_runtime=None))
    print(f"dvf router: routing ({', '.join(listen) or tc.config_file})", flush=True)
    heartbeat, idle = Heartbeat(tc.health_file), threading.Event()
    try:
        while True:
            heartbeat.beat(True)  # a router is healthy while its session is open
            idle.wait(heartbeat.every_s)
    except Stop:
        return 0
    finally:
        session.close()


def cmd_router(args: argparse.Namespace) -> int:
    """A Zenoh router (for client-mode deployments)."""
    if (args.run_id is None) != (args.grid is None):
        raise UsageError("give --run-id and --grid together (the run whose processes are members), or neither")
    if args.run_id is None:
        return main(flags.transport_config(args))
    flags.check_run_id(args.run_id)
    return main(flags.member_transport(args, args.run_id, load_grid(args.grid).distributors, "router", "router"))


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf router`."""
    p = flags.add_command(
        sub, "router", "a Zenoh router for client-mode deployments (compose, many hosts)",
        "A Zenoh router in a Python session, for runs whose processes are clients of one router (several "
        "hosts, docker-compose, access control): it routes every message between them until SIGTERM or "
        "Ctrl-C. It listens on tcp/0.0.0.0:7447 unless given --listen or a --zenoh-config with its own "
        "endpoints, and writes no file (but --health-file).",
        ["dvf router --zenoh-config secrets/zenoh/router.json5",
         "dvf router --listen tcp/0.0.0.0:7447 --run-id B-dvf-s0-t0 --grid B"])
    flags.add_transport(p, mode="router")
    p.add_argument("--run-id", help="the run this router serves: its processes are members, whose links may make a "
                                    "put wait; toward any other session (an observer) puts drop when its link backs up "
                                    "(docs/distributed.md#observers); needs --grid")
    p.add_argument("--grid", help="the run's grid (name or TOML path): its distributors are members; needs --run-id")
    p.set_defaults(func=cmd_router, end_process=True)
