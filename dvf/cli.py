"""The `dvf` command line: argparse only; each command calls into the packages."""

from __future__ import annotations

import argparse
import json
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

    p = sub.add_parser("grid", help="validate and describe a grid")
    p.add_argument("--grid", required=True, help="grid name or path")
    p.set_defaults(func=cmd_grid)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dvf` console script."""
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UserError, GridError, ConfigError) as e:
        print(f"dvf {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"dvf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
