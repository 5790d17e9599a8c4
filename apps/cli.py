"""The `dvf` command line: the only module that imports every command; each command's parser lives beside its code."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from dvf.errors import EXIT_USAGE, DvfError
from dvf.signals import Stop

# The modules of apps/ with a register(sub), in the order `dvf --help` lists them.
COMMANDS = ("report", "study", "grids", "launcher", "demo", "roles", "router", "compose", "watch", "acl")


def build_parser(commands: tuple[str, ...] = COMMANDS) -> argparse.ArgumentParser:
    """The argparse tree of these command modules (all by default)."""
    ap = argparse.ArgumentParser(prog="dvf", description="Distributed Value Functions (Schneider et al., 1999) "
                                 "on a simulated DC power grid, in process or over Zenoh.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in commands:
        importlib.import_module(f"apps.{name}").register(sub)
    return ap


def main(argv: list[str] | None = None, commands: tuple[str, ...] = COMMANDS) -> int:
    """Entry point of the `dvf` console script: a user's error is one line and exit code 2.

    A role process (`python -m node_agent`) loads only its own command module: a process per node starts faster.
    """
    ap = build_parser(commands)
    args = ap.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
    except DvfError as e:
        print(f"dvf {args.command}: error: {e}", file=sys.stderr)
        code = EXIT_USAGE
    except (KeyboardInterrupt, Stop):
        print(f"dvf {args.command}: interrupted", file=sys.stderr)
        code = 130
    except BrokenPipeError:  # `dvf grid ... | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 0
    if getattr(args, "end_process", False):
        # A Zenoh process has closed its session and written its files by now: end it here, since
        # the interpreter's own exit waits on every leftover non-daemon thread (zenoh's included).
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
