"""`dvf compose`: the docker-compose file of a grid (a router, the plant, the orchestrator, one service per node)."""

from __future__ import annotations

from plant.grid import load_grid

HEADER = """\
# Written by `dvf compose --grid {grid}`; edit the generator, not this file.
# Every process is a Zenoh client of the router service (access control holds only through it).
# Results, events and checkpoints land in the `runs` volume under /runs/{grid}.
"""


def compose_yaml(grid: str, algorithm: str = "dvf", learn_steps: int = 60000, eval_steps: int = 60000,
                 base: str = "python:3.11-slim") -> str:
    """The compose file as text (hand-written YAML: no extra dependency, stable output)."""
    g = load_grid(grid)
    name = g.name
    run_id = f"{name}-{algorithm}-s0-t0"
    common = ["--grid", name, "--algorithm", algorithm, "--learn-steps", str(learn_steps), "--eval-steps",
              str(eval_steps), "--run-id", run_id, "--mode", "client", "--connect", "tcp/router:7447",
              "--connect-timeout", "60", "--checkpoint-dir", f"/runs/{name}/checkpoints", "--checkpoint-every",
              "1000"]
    services: list[tuple[str, list[str], str]] = [
        ("router", ["dvf", "router", "--listen", "tcp/0.0.0.0:7447"], "unless-stopped"),
        ("orchestrator", ["dvf", "orchestrator", *common, "--out", f"/runs/{name}", "--quiet"], "on-failure"),
        ("plant", ["dvf", "plant", *common], "on-failure"),
    ]
    services += [(f"node-{d.lower()}", ["dvf", "node", "--id", d, *common], "on-failure") for d in g.distributors]
    out = [HEADER.format(grid=name), 'version: "3.8"', "", "x-dvf: &dvf", "  image: dvf:latest", "  build:",
           "    context: .", "    args:", f"      BASE: {base}", "  init: true", "  volumes:", "    - runs:/runs",
           "  environment:", '    PYTHONUNBUFFERED: "1"', "", "services:"]
    for svc, argv, restart in services:
        out += [f"  {svc}:", "    <<: *dvf", f"    restart: {restart}"]
        if svc != "router":
            out += ["    depends_on:", "      - router"]
        out.append("    command: [" + ", ".join(f'"{a}"' for a in argv) + "]")
    out += ["", "volumes:", "  runs: {}", ""]
    return "\n".join(out)


def service_commands(text: str) -> dict[str, list[str]]:
    """Service name -> argv, read back from a compose file written by compose_yaml."""
    import json

    cmds, current = {}, None
    for line in text.splitlines():
        if line.startswith("  ") and not line.startswith("   ") and line.strip().endswith(":"):
            current = line.strip()[:-1]
        elif line.strip().startswith("command:") and current:
            cmds[current] = json.loads(line.split("command:", 1)[1].strip())
    return cmds
