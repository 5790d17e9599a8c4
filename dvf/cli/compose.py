"""`dvf compose`: the docker-compose file of a grid (a router, the plant, the orchestrator, one service per node)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dvf.config import default_run_id, rule_name
from dvf.errors import UsageError
from dvf.roles import flags
from plant.grid import load_grid

ZENOHD_IMAGE = "eclipse/zenoh:1.10.2"  # the zenohd release that eclipse-zenoh 1.10.2 (our wire) speaks
HEALTH_FILE = "/tmp/dvf.health"  # noqa: S108 - inside the container, private to it
OVERRIDE_FILE = "docker-compose.dvf-router.yml"
ROUTER_PORT = "127.0.0.1:7447:7447"  # host address:port -> the router's 7447

HEADER = """\
# Written by `dvf compose --grid {grid}{router_flag}`; edit the generator, not this file.
# Every process is a Zenoh client of the router service (access control holds only through it).
# Results, events and checkpoints land in the `runs` volume under /runs/{grid}.
"""

OVERRIDE_HEADER = f"""\
# Written by `dvf compose --router-override`; edit the generator, not this file.
# The router from our own image (`dvf router`) instead of {ZENOHD_IMAGE}, for hosts that reach no
# registry: docker-compose -f docker-compose.yml -f {OVERRIDE_FILE} up
"""


def _argv(argv: list[str]) -> str:
    return "[" + ", ".join(json.dumps(a) for a in argv) + "]"


def _healthcheck(indent: str) -> list[str]:
    """A probe of the heartbeat file that every dvf process touches while connected."""
    return [f"{indent}healthcheck:", f"{indent}  test: {_argv(['CMD', 'python', '-m', 'dvf.health', HEALTH_FILE])}",
            f"{indent}  interval: 5s", f"{indent}  timeout: 5s", f"{indent}  retries: 3",
            f"{indent}  start_period: 60s"]


def _dvf_router_command(*member_of: str) -> list[str]:
    """`dvf router`'s command; `member_of` ("--run-id", R, "--grid", G) lets no observer slow run R."""
    return ["dvf", "router", "--listen", "tcp/0.0.0.0:7447", "--health-file", HEALTH_FILE, *member_of]


def compose_yaml(grid: str, algorithm: str = "dvf", learn_steps: int = 60000, eval_steps: int = 60000,
                 base: str = "python:3.11-slim", router: str = "zenohd",
                 checkpoint_every: int = flags.CHECKPOINT_EVERY, agents: tuple[str, ...] = (),
                 on_agent_fault: str = "continue") -> str:
    """The compose file as text (hand-written YAML: no extra dependency, stable output).

    router "zenohd" runs the official image with configs/zenoh/router.json5; "dvf" runs `dvf router`.
    agents: --agent's values (NAME or D3=NAME), for every service; a bad one is a UsageError. Names are checked,
    not loaded: the agents' files are the image's (examples/ is in it), not this host's.
    """
    if router not in ("zenohd", "dvf"):
        raise ValueError(f"router {router!r}: use zenohd or dvf")
    g = load_grid(grid)
    name = g.name
    pairs = flags.agent_pairs(list(agents), g.distributors, load=False)
    run_id = default_run_id(name, rule_name(algorithm, pairs), 0, 0)
    common = ["--grid", name, "--algorithm", algorithm, "--learn-steps", str(learn_steps), "--eval-steps",
              str(eval_steps), "--run-id", run_id, "--mode", "client", "--connect", "tcp/router:7447",
              "--connect-timeout", "60", "--checkpoint-dir", f"/runs/{name}/checkpoints", "--checkpoint-every",
              str(checkpoint_every), "--health-file", HEALTH_FILE]
    for a in agents:
        common += ["--agent", a]
    if on_agent_fault != "continue":
        common += ["--on-agent-fault", on_agent_fault]
    services: list[tuple[str, list[str], str]] = [
        ("orchestrator", ["dvf", "orchestrator", *common, "--out", f"/runs/{name}"], "on-failure"),
        ("plant", ["dvf", "plant", *common], "on-failure"),
    ]
    services += [(f"node-{d.lower()}", ["dvf", "node", "--id", d, *common], "on-failure") for d in g.distributors]
    flag = " --router dvf" if router == "dvf" else ""
    out = [HEADER.format(grid=name, router_flag=flag), 'version: "3.8"', "", "x-dvf: &dvf", "  image: dvf:latest",
           "  build:", "    context: .", "    args:", f"      BASE: {base}", "  init: true", "  volumes:",
           "    - runs:/runs", "  environment:", '    PYTHONUNBUFFERED: "1"', *_healthcheck("  "), "", "services:"]
    # Published on the host's loopback only, for `dvf watch` there: this router has no access control.
    ports = ["    ports:", f'      - "{ROUTER_PORT}"']
    if router == "dvf":
        out += ["  router:", "    <<: *dvf", "    restart: unless-stopped", *ports,
                f"    command: {_argv(_dvf_router_command('--run-id', run_id, '--grid', name))}"]
    else:
        out += ["  router:", f"    image: {ZENOHD_IMAGE}", "    init: true", "    restart: unless-stopped", *ports,
                "    volumes:", "      - ./configs/zenoh/router.json5:/cfg/router.json5:ro",
                f"    command: {_argv(['-c', '/cfg/router.json5'])}"]
    for svc, argv, restart in services:
        out += [f"  {svc}:", "    <<: *dvf", f"    restart: {restart}", "    depends_on:", "      - router",
                f"    command: {_argv(argv)}"]
    out += ["", "volumes:", "  runs: {}", ""]
    return "\n".join(out)


def router_override_yaml(base: str = "python:3.11-slim") -> str:
    """An override file that swaps the zenohd router of compose_yaml for `dvf router` from our image."""
    out = [OVERRIDE_HEADER, 'version: "3.8"', "", "services:", "  router:", "    image: dvf:latest", "    build:",
           "      context: .", "      args:", f"        BASE: {base}", f"    command: {_argv(_dvf_router_command())}",
           *_healthcheck("    "), ""]
    return "\n".join(out)


def service_commands(text: str) -> dict[str, list[str]]:
    """Service name -> argv, read back from a compose file written by compose_yaml."""
    cmds, current = {}, None
    for line in text.splitlines():
        if line.startswith("  ") and not line.startswith("   ") and line.strip().endswith(":"):
            current = line.strip()[:-1]
        elif line.strip().startswith("command:") and current:
            cmds[current] = json.loads(line.split("command:", 1)[1].strip())
    return cmds


def cmd_compose(args: argparse.Namespace) -> int:
    """Write the docker-compose file of a grid, or the override that runs `dvf router` instead of zenohd."""
    if args.router_override:
        text = router_override_yaml()
    else:  # argparse asks for --grid or --router-override
        for flag, n in (("--learn-steps", args.learn_steps), ("--eval-steps", args.eval_steps),
                        ("--checkpoint-every", args.checkpoint_every)):
            if n < 1:
                raise UsageError(f"{flag} must be >= 1, got {n}")
        text = compose_yaml(args.grid, args.algorithm, args.learn_steps, args.eval_steps, router=args.router,
                            checkpoint_every=args.checkpoint_every, agents=tuple(args.agent),
                            on_agent_fault=args.on_agent_fault)
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf compose`."""
    p = flags.add_command(
        sub, "compose", "write the docker-compose file of a grid",
        "Writes the docker-compose file of one distributed run of a grid: a router service (the official "
        "eclipse/zenoh image, or --router dvf), the orchestrator, the plant and one service per distributor, "
        "every process a Zenoh client of the router, its results and checkpoints in the runs volume. It "
        "writes one file, --out FILE (default: standard output); --router-override writes instead the "
        "override file that swaps zenohd for dvf router.",
        ["dvf compose --grid B --out docker-compose.yml",
         "dvf compose --grid B --agent D3=examples/agents/sarsa.py:Sarsa --out docker-compose.yml"])
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--grid", help=flags.GRID_HELP)
    what.add_argument("--router-override", dest="router_override", action="store_true",
                      help="write instead the override file that swaps zenohd for `dvf router`")
    p.add_argument("--router", default="zenohd", choices=("zenohd", "dvf"),
                   help="router service: the official eclipse/zenoh image (default) or `dvf router` from our image")
    p.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=flags.CHECKPOINT_EVERY,
                   help=f"ticks between checkpoints of every process (default {flags.CHECKPOINT_EVERY})")
    p.add_argument("--algorithm", default="dvf", help="global, local, dreward or dvf (default dvf)")
    flags.add_agent_flags(p)
    p.add_argument("--learn-steps", dest="learn_steps", type=int, default=60000, help="learning ticks (default 60000)")
    p.add_argument("--eval-steps", dest="eval_steps", type=int, default=60000, help="evaluation ticks (default 60000)")
    flags.add_out(p, "FILE", "the file to write, - for standard output (default -)", default="-")
    p.set_defaults(func=cmd_compose)
