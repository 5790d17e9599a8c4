"""The `dvf` command line: argparse only; each command calls into the packages."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

from dvf.config import ConfigError
from plant.grid import GridError

EXIT_USAGE = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, no traceback."""


def _experiment_cfg(args: argparse.Namespace):
    from orchestrator.config import load_experiment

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


def _add_protocol(p: argparse.ArgumentParser, trials: bool = True) -> None:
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


def _default_config(args: argparse.Namespace) -> None:
    from orchestrator.config import PAPER

    if getattr(args, "config", None) is None:
        args.config = PAPER


# ---- commands ----------------------------------------------------------------------------------


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run algorithms x trials on one grid with the in-process engine."""
    from orchestrator.experiment import format_table, run_experiment, write_summary
    from plant.grid import load_grid

    _default_config(args)
    cfg = _experiment_cfg(args)
    load_grid(args.grid)  # validate before spawning workers
    records, curves, wall = run_experiment(cfg, [args.grid], cfg.algorithms, cfg.protocol.trials,
                                           workers=args.workers, show_progress=not args.quiet)
    path = write_summary(Path(args.out), cfg, records, wall, curves)
    from orchestrator.experiment import summarize

    print(format_table(summarize(records), cfg.algorithms))
    steps = len(records) * cfg.protocol.total_steps
    print(f"{len(records)} runs, {steps} run-ticks in {wall:.1f} s ({steps / wall:,.0f} run-ticks/s); wrote {path}")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    """Run the paper's whole experiment on all grids and write Table 1, Fig. 3 and Fig. 2 likes."""
    from orchestrator import report
    from orchestrator.experiment import format_table, run_experiment, summarize, write_summary
    from plant.grid import load_grid
    from plant.oracle import oracle

    _default_config(args)
    cfg = _experiment_cfg(args)
    grids = [g.strip() for g in args.grids.split(",")] if args.grids else list(cfg.grids)
    loaded = {g: load_grid(g) for g in grids}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records, curves, wall = run_experiment(cfg, grids, cfg.algorithms, cfg.protocol.trials,
                                           workers=args.workers, show_progress=not args.quiet)
    orc = {g: asdict(oracle(loaded[g])) for g in grids}
    write_summary(out, cfg, records, wall, curves, extra={"oracle": orc})
    table = summarize(records)
    (out / "table.md").write_text(report.table_markdown(table, orc))
    for g in grids:
        labels = [f"{r.algorithm}:{r.trial}" for r in records if r.grid == g]
        report.plot_costs(out / f"fig3_{g}.png", g, curves[g], labels, 100, cfg.protocol.learn_steps,
                          orc[g]["best_cost"])
        report.draw_grid(out / f"grid_{g}.png", loaded[g])
    print(format_table(table, cfg.algorithms))
    print(f"wrote {out / 'table.md'}, {out / 'summary.json'}, fig3_*.png and grid_*.png in {wall:.1f} s")
    return 0


def cmd_oracle(args: argparse.Namespace) -> int:
    """Best static resistor setting of a grid (the lower bound) and the cost of random settings."""
    from plant.grid import load_grid
    from plant.oracle import oracle

    g = load_grid(args.grid)
    res = oracle(g, restarts=args.restarts)
    if args.json:
        print(json.dumps(asdict(res)))
        return 0
    print(f"grid {g.name}: {g.n_lines} lines, {res.n_settings:,} settings, search: {res.method}")
    print(f"  best static setting   cost {res.best_cost:.4f} per step at levels {','.join(map(str, res.best_level))}")
    print(f"  all resistors minimum cost {res.all_min_cost:.4f}")
    print(f"  random settings       cost {res.random_cost_mean:.2f} ± {res.random_cost_std:.2f} (sd, n={res.n_random})")
    return 0


def cmd_solve(args: argparse.Namespace) -> int:
    """Voltages of every distributor and city for one resistor setting."""
    import numpy as np

    from plant import physics, spaces
    from plant.grid import load_grid

    g = load_grid(args.grid)
    if args.resistance_index is None:
        level = g.line_level.copy()
    else:
        try:
            level = np.array([int(x) for x in args.resistance_index.split(",")], dtype=np.int64)
        except ValueError:
            raise UserError(f"--resistance-index {args.resistance_index!r}: give {g.n_lines} integers "
                            f"separated by commas, one per line in ascending line id") from None
        if level.size != g.n_lines:
            raise UserError(f"--resistance-index has {level.size} values but grid {g.name} has {g.n_lines} lines "
                            f"(ids {', '.join(map(str, g.line_ids))}); give one per line")
        bad = np.flatnonzero((level < 0) | (level >= g.physics.n_levels))
        if bad.size:
            raise UserError(f"--resistance-index: level {level[bad[0]]} of line {g.line_ids[bad[0]]} out of range; "
                            f"use 0..{g.physics.n_levels - 1}")
    v = physics.solve(physics.circuit(g), level[None])[0]
    short = spaces.shortfall_volt(g, v[None])[0]
    res = {
        "grid": g.name,
        "resistance_index": level.tolist(),
        "resistance_ohm": g.resistance_ohm(level).tolist(),
        "voltage_volt": {n: float(v[i]) for i, n in enumerate(g.bus_names[: g.n_unknown])},
        "shortfall_volt": {c: float(short[k]) for k, c in enumerate(g.cities)},
        "cost": float(short.sum()),
    }
    if args.json:
        print(json.dumps(res))
        return 0
    for n, val in res["voltage_volt"].items():
        extra = ""
        if n in g.cities:
            k = g.cities.index(n)
            extra = f"   wants {g.city_v_des_volt[k]:g} V, short {short[k]:.4f} V"
        print(f"{n:>8} {val:12.6f} V{extra}")
    print(f"cost per step {res['cost']:.6f}")
    return 0


def cmd_grid(args: argparse.Namespace) -> int:
    """Validate and describe a grid."""
    from plant.grid import LineKind, load_grid

    g = load_grid(args.grid)
    kinds = g.line_kind
    print(f"grid {g.name} ({g.source}): {g.description}")
    print(f"  {g.n_dist} distributors, {g.n_city} cities, {g.n_prov} providers, {g.n_lines} lines")
    print(f"  {'node':>6} {'lines':<28} {'states':>8} {'actions':>8} {'Q entries':>10}  neighbours")
    for i, d in enumerate(g.distributors):
        mine = [li for li in range(g.n_lines) if g.line_a[li] == i or g.line_b[li] == i]
        desc = []
        for li in mine:
            other = g.line_b[li] if g.line_a[li] == i else g.line_a[li]
            desc.append(f"{g.line_ids[li]}:{g.bus_names[other]}")
        nb = ",".join(g.distributors[j] for j in g.neighbours[i]) or "-"
        print(f"  {d:>6} {' '.join(desc):<28} {g.n_states[i]:>8} {g.n_actions[i]:>8} "
              f"{g.n_states[i] * g.n_actions[i]:>10}  {nb}")
    n_kind = {k.name.lower(): int((kinds == k).sum()) for k in LineKind}
    print(f"  line kinds: {n_kind}")
    print(f"  Q-table memory: {g.table_entries * 4 / 2**20:.2f} MiB per run (float32)")
    return 0


# ---- distributed run ---------------------------------------------------------------------------


def _add_run(p: argparse.ArgumentParser, grid_required: bool = True) -> None:
    p.add_argument("--grid", required=grid_required, help="grid name (A, B, C, D) or path to a grid TOML")
    p.add_argument("--algorithm", default="dvf", help="global, local, dreward or dvf (default dvf)")
    p.add_argument("--trial", type=int, default=0, help="trial index: selects the random streams (default 0)")
    _add_protocol(p, trials=False)
    p.add_argument("--run-id", dest="run_id", help="key prefix dvf/<run-id>/ (default GRID-ALGORITHM-sSEED-tTRIAL)")
    p.add_argument("--tick-timeout", dest="tick_timeout", type=float, default=5.0,
                   help="seconds a tick waits for a missing message before treating its sender as holding (default 5)")
    p.add_argument("--start-timeout", dest="start_timeout", type=float, default=60.0,
                   help="seconds the orchestrator waits for every process to be ready (default 60)")
    p.add_argument("--checkpoint-dir", dest="checkpoint_dir",
                   help="checkpoint directory; a node restores its table from it on start (dvf up: OUT/checkpoints)")
    p.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=0,
                   help="ticks between checkpoints; 0 = only when the process stops (default 0)")


def _add_transport(p: argparse.ArgumentParser, mode: str = "peer") -> None:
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


def _run_config(args: argparse.Namespace):
    from node_agent.weights import check_algorithm
    from orchestrator.config import RunConfig, default_run_id
    from plant.grid import load_grid

    _default_config(args)
    try:
        check_algorithm(args.algorithm)
    except ValueError as e:
        raise UserError(str(e)) from None
    load_grid(args.grid)
    cfg = _experiment_cfg(args)
    if args.trial < 0:
        raise UserError("--trial must be >= 0")
    run_id = args.run_id or default_run_id(args.grid, args.algorithm, cfg.protocol.seed, args.trial)
    from dvf.wire import Keys, WireError

    try:
        Keys(run_id)
    except WireError as e:
        raise UserError(f"--run-id: {e}") from None
    if args.checkpoint_every < 0:
        raise UserError("--checkpoint-every must be >= 0")
    return RunConfig(args.grid, args.algorithm, args.trial, cfg, run_id, args.tick_timeout, args.start_timeout,
                     args.checkpoint_dir, args.checkpoint_every)


def _transport(args: argparse.Namespace):
    from dvf.transport import TransportConfig

    return TransportConfig(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect),
                           lease_ms=args.lease_ms, connect_timeout_s=args.connect_timeout,
                           config_file=args.zenoh_config, health_file=args.health_file)


def _common_argv(args: argparse.Namespace) -> list[str]:
    """The run flags, as a command line that every process of `dvf up` is started with."""
    out = ["--grid", str(args.grid), "--algorithm", args.algorithm, "--trial", str(args.trial)]
    for flag, val in (("--config", args.config), ("--seed", args.seed), ("--learn-steps", args.learn_steps),
                      ("--eval-steps", args.eval_steps), ("--episode-steps", args.episode_steps),
                      ("--run-id", args.run_id), ("--tick-timeout", args.tick_timeout),
                      ("--start-timeout", args.start_timeout), ("--checkpoint-dir", args.checkpoint_dir),
                      ("--checkpoint-every", args.checkpoint_every or None)):
        if val is not None:
            out += [flag, str(val)]
    for s in args.set or []:
        out += ["--set", s]
    return out


def cmd_plant(args: argparse.Namespace) -> int:
    """The plant process of a distributed run."""
    from plant.service import main as plant_main

    return plant_main(_transport(args), _run_config(args))


def cmd_node(args: argparse.Namespace) -> int:
    """One distributor process of a distributed run."""
    from node_agent.service import main as node_main
    from plant.grid import load_grid

    rc = _run_config(args)
    load_grid(rc.grid).node_index(args.id)
    return node_main(_transport(args), rc, args.id)


def cmd_orchestrator(args: argparse.Namespace) -> int:
    """The orchestrator process of a distributed run."""
    from orchestrator.service import main as orch_main

    return orch_main(_transport(args), _run_config(args), Path(args.out), progress=not args.quiet)


def cmd_up(args: argparse.Namespace) -> int:
    """Every process of one distributed run on this machine, as Zenoh peers on loopback."""
    from orchestrator.launcher import resume, up

    if args.resume is not None:
        try:
            code = resume(Path(args.resume))
        except ValueError as e:
            raise UserError(str(e)) from None
        args.out = args.resume
    elif args.grid is None:
        raise UserError("give --grid for a new run, or --resume DIR to continue a stopped one")
    else:
        code = _up_new(args, up)
    if code == 0:
        summary = json.loads((Path(args.out) / "summary.json").read_text())
        run = summary["runs"][0]
        print(f"{run['grid']}/{run['algorithm']} trial {run['trial']}: eval avg cost {run['eval_avg_cost']}, "
              f"{summary.get('ticks_per_second')} ticks/s, cost_series_sha256 {run['cost_series_sha256'][:16]}...")
    return code


def _up_new(args: argparse.Namespace, up) -> int:
    rc = _run_config(args)
    args.run_id = rc.run_id
    if args.checkpoint_dir is None:
        # A fresh run: checkpoints of an earlier run in the same directory must not leak into it.
        ckpt = Path(args.out) / "checkpoints"
        shutil.rmtree(ckpt, ignore_errors=True)
        args.checkpoint_dir = str(ckpt)
    return up(rc.grid, _common_argv(args), Path(args.out))


def cmd_demo(args: argparse.Namespace) -> int:
    """Learn grid B over Zenoh and compare with the in-process engine and the local baseline."""
    from orchestrator.demo import demo

    return demo(Path(args.out), args.grid, args.learn_steps, args.eval_steps)


def cmd_router(args: argparse.Namespace) -> int:
    """A Zenoh router (for client-mode deployments)."""
    from dvf.router import main as router_main

    return router_main(_transport(args))


def cmd_compose(args: argparse.Namespace) -> int:
    """Write the docker-compose file of a grid, or the override that runs `dvf router` instead of zenohd."""
    from orchestrator.compose import compose_yaml, router_override_yaml

    if args.router_override:
        text = router_override_yaml()
    elif not args.grid:
        raise UserError("compose needs --grid NAME (or --router-override for the router override file)")
    else:
        for flag, n in (("--learn-steps", args.learn_steps), ("--eval-steps", args.eval_steps),
                        ("--checkpoint-every", args.checkpoint_every)):
            if n < 1:
                raise UserError(f"{flag} must be >= 1, got {n}")
        text = compose_yaml(args.grid, args.algorithm, args.learn_steps, args.eval_steps, router=args.router,
                            checkpoint_every=args.checkpoint_every)
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0


def cmd_acl(args: argparse.Namespace) -> int:
    """Write a router config with users and access control, and one client config per process."""
    from orchestrator import acl
    from plant.grid import load_grid

    g = load_grid(args.grid)
    tls_dir = Path(args.tls_dir).resolve() if args.tls_dir else None
    connect = args.connect or ("tls/router:7447" if tls_dir else "tcp/router:7447")
    if args.listen.startswith("tls/") and tls_dir is None:
        raise UserError(f"--listen {args.listen} needs --tls-dir DIR with the certificates "
                        f"(make them with: deploy/gen-certs.sh DIR)")
    if tls_dir is not None:
        for flag, ep in (("--listen", args.listen), ("--connect", connect)):
            if not ep.startswith("tls/"):
                raise UserError(f"{flag} {ep}: with --tls-dir use a tls/ endpoint, e.g. tls/{ep.split('/', 1)[-1]}")
        # Check every file before writing any, so a failed call leaves no half-made config behind.
        names = acl.tls_names(g)
        missing = [p for p in [tls_dir / "ca.pem", *(tls_dir / f"{n}.{e}" for n in names for e in ("pem", "key"))]
                   if not p.is_file()]
        if missing:
            force = "--force " if (tls_dir / "ca.pem").exists() else ""  # the script keeps an existing CA
            raise UserError(f"{missing[0]} is missing ({len(missing)} certificate files in all); make them with: "
                            f"deploy/gen-certs.sh {force}{args.tls_dir} {' '.join(names)}")

    def tls(name: str, side) -> dict | None:
        # Absolute paths, like the dictionary file's: processes may start from any directory.
        return side(*(str(tls_dir / f) for f in ("ca.pem", f"{name}.pem", f"{name}.key"))) if tls_dir else None

    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    creds = acl.credentials(g)
    dictionary = out / "credentials.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in creds.items()))
    dictionary.chmod(0o600)
    (out / "router.json5").write_text(acl.dumps(acl.router_config(g, args.listen, str(dictionary.resolve()),
                                                                  tls("router", acl.tls_listen))))
    for user, password in creds.items():
        path = out / f"{user}.json5"
        path.write_text(acl.dumps(acl.client_config(user, password, connect, tls(user, acl.tls_connect))))
        path.chmod(0o600)
    print(f"wrote {out}/router.json5 (start it with: dvf router --zenoh-config {out}/router.json5) and "
          f"{len(creds)} client configs (give each process --mode client --zenoh-config {out}/<id>.json5)"
          + (f"; mutual TLS with the certificates in {tls_dir}" if tls_dir else ""))
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """A live view of a running grid; subscribes only."""
    from dvf.wire import Keys, WireError
    from orchestrator.watch import main as watch_main

    try:
        Keys(args.run_id)
    except WireError as e:
        raise UserError(f"--run-id: {e}") from None
    return watch_main(_transport(args), args.run_id, args.seconds)


# ---- parser ------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The argparse tree of every command."""
    ap = argparse.ArgumentParser(prog="dvf", description="Distributed Value Functions (Schneider et al., 1999) "
                                 "on a simulated DC power grid, in process or over Zenoh.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("experiment", help="algorithms x trials on one grid, in process")
    p.add_argument("--grid", required=True, help="grid name (A, B, C, D) or path to a grid TOML")
    p.add_argument("--algorithms", help="comma list of global,local,dreward,dvf (default all)")
    _add_protocol(p)
    p.add_argument("--out", default="runs/experiment", help="output directory (default runs/experiment)")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("table", help="the paper's Table 1 on all grids, with plots")
    p.add_argument("--grids", help="comma list of grids (default A,B,C,D)")
    p.add_argument("--algorithms", help="comma list of global,local,dreward,dvf (default all)")
    _add_protocol(p)
    p.add_argument("--out", default="runs/table", help="output directory (default runs/table)")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("oracle", help="best static setting of a grid and the cost of random ones")
    p.add_argument("--grid", required=True, help="grid name or path")
    p.add_argument("--restarts", type=int, default=200, help="local-search restarts on large grids (default 200)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("solve", help="voltages of a grid at one resistor setting")
    p.add_argument("--grid", required=True, help="grid name or path")
    p.add_argument("--resistance-index", dest="resistance_index",
                   help="one level 0..5 per line, in ascending line id, comma separated (default: the file's)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("up", help="a whole distributed run on this machine (one process per distributor)")
    _add_run(p, grid_required=False)
    p.add_argument("--out", default="runs/up", help="output directory (default runs/up)")
    p.add_argument("--resume", metavar="DIR", help="continue the stopped run in DIR (its pids.json and checkpoints)")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("demo", help="learn grid B over Zenoh; compare with the engine and the local baseline")
    p.add_argument("--grid", default="B", help="grid (default B)")
    p.add_argument("--learn-steps", dest="learn_steps", type=int, default=15000, help="learning ticks (default 15000)")
    p.add_argument("--eval-steps", dest="eval_steps", type=int, default=3000, help="evaluation ticks (default 3000)")
    p.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("orchestrator", help="the orchestrator process of a distributed run")
    _add_run(p)
    _add_transport(p)
    p.add_argument("--out", default="runs/up", help="output directory (default runs/up)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_orchestrator)

    p = sub.add_parser("plant", help="the plant process of a distributed run")
    _add_run(p)
    _add_transport(p)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("node", help="one distributor process of a distributed run")
    p.add_argument("--id", required=True, help="distributor id, e.g. D2")
    _add_run(p)
    _add_transport(p)
    p.set_defaults(func=cmd_node)

    p = sub.add_parser("router", help="a Zenoh router for client-mode deployments (compose, many hosts)")
    _add_transport(p, mode="router")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("compose", help="write the docker-compose file of a grid")
    p.add_argument("--grid", help="grid name or path")
    p.add_argument("--router", default="zenohd", choices=("zenohd", "dvf"),
                   help="router service: the official eclipse/zenoh image (default) or `dvf router` from our image")
    p.add_argument("--router-override", dest="router_override", action="store_true",
                   help="write instead the override file that swaps zenohd for `dvf router`")
    p.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=1000,
                   help="ticks between checkpoints of every process (default 1000)")
    p.add_argument("--algorithm", default="dvf", help="global, local, dreward or dvf (default dvf)")
    p.add_argument("--learn-steps", dest="learn_steps", type=int, default=60000, help="learning ticks (default 60000)")
    p.add_argument("--eval-steps", dest="eval_steps", type=int, default=60000, help="evaluation ticks (default 60000)")
    p.add_argument("--out", default="-", help="file to write (default: standard output)")
    p.set_defaults(func=cmd_compose)

    p = sub.add_parser("watch", help="a live terminal view of a running grid (subscribes only)")
    p.add_argument("--run-id", dest="run_id", required=True, help="the run to watch, e.g. B-dvf-s0-t0")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    _add_transport(p, mode="client")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("acl", help="router and client zenoh configs: users, passwords, per-node access control")
    p.add_argument("--grid", required=True, help="grid name or path")
    p.add_argument("--out-dir", dest="out_dir", required=True, help="directory for the configs (keep it private)")
    p.add_argument("--listen", default="tcp/0.0.0.0:7447", help="router endpoint (default tcp/0.0.0.0:7447)")
    p.add_argument("--connect", help="endpoint clients connect to (default tcp/router:7447, with --tls-dir "
                   "tls/router:7447)")
    p.add_argument("--tls-dir", dest="tls_dir", help="certificates from deploy/gen-certs.sh DIR: mutual TLS on top "
                   "of users and ACL (needs --listen tls/HOST:PORT)")
    p.set_defaults(func=cmd_acl)

    p = sub.add_parser("grid", help="validate and describe a grid")
    p.add_argument("--grid", required=True, help="grid name or path")
    p.set_defaults(func=cmd_grid)
    return ap


def _runtime_errors() -> tuple[type[Exception], ...]:
    """Error types of the distributed runtime, imported only if a command loaded them."""
    out: list[type[Exception]] = []
    if "dvf.transport" in sys.modules:
        out.append(sys.modules["dvf.transport"].TransportError)
    if "dvf.checkpoint" in sys.modules:
        out.append(sys.modules["dvf.checkpoint"].CheckpointError)
    if "orchestrator.service" in sys.modules:
        out.append(sys.modules["orchestrator.service"].OrchestratorError)
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dvf` console script."""
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UserError, GridError, ConfigError, *_runtime_errors()) as e:
        print(f"dvf {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"dvf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
