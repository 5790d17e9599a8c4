"""The `dvf` command line: the only module that imports every command; each command's parser lives beside its code."""

from __future__ import annotations

import argparse
import sys

from apps import acl, compose, demo, grids, launcher, report, roles, router, watch
from dvf.errors import EXIT_USAGE, DvfError

COMMANDS = (report, grids, launcher, demo, roles, router, compose, watch, acl)  # in the order `dvf --help` lists


def build_parser() -> argparse.ArgumentParser:
    """The argparse tree of every command."""
    ap = argparse.ArgumentParser(prog="dvf", description="Distributed Value Functions (Schneider et al., 1999) "
                                 "on a simulated DC power grid, in process or over Zenoh.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dvf` console script: a user's error is one line and exit code 2."""
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DvfError as e:
        print(f"dvf {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"dvf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
