"""The `dvf` command line: the only module that imports every command; each command's parser lives beside its code."""

from __future__ import annotations

import argparse
import importlib
import sys

from dvf import __version__, command

# The modules with a register(sub), in the order `dvf --help` lists them.
COMMANDS = ("dvf.cli.report", "dvf.cli.study", "dvf.cli.grids", "dvf.cli.launcher", "dvf.cli.demo",
            "dvf.roles.commands", "dvf.cli.router", "dvf.cli.compose", "dvf.cli.watch", "dvf.cli.acl",
            "dvf.cli.agents")
DESCRIPTION = ("Distributed Value Functions (Schneider, Wong, Moore and Riedmiller, ICML 1999) on a simulated "
               "DC power grid: in process, or as one Zenoh process per distributor.")


def build_parser(commands: tuple[str, ...] = COMMANDS) -> argparse.ArgumentParser:
    """The argparse tree of these command modules (all by default)."""
    ap = argparse.ArgumentParser(prog="dvf", description=DESCRIPTION)
    ap.add_argument("--version", action="version", version=f"dvf {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in commands:
        importlib.import_module(name).register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dvf` console script (see dvf.command.run)."""
    return command.run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
