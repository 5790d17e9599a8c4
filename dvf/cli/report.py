"""`dvf experiment` and `dvf table`: engine runs and their reports (Table 1, Fig. 3 curves, Fig. 2 drawings)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dvf.config import ALGORITHMS
from dvf.roles import flags
from plant.grid import Grid

ALGORITHM_NAMES = {"global": "Global reward", "local": "Local", "dreward": "Dist. reward", "dvf": "Dist. value fn"}

# The paper's Table 1 as far as our copy has it (docs/model.md section 11): (mean, ci95, rank); None = lost.
PAPER_TABLE: dict[str, dict[str, tuple[float | None, float | None, int]]] = {
    "A": {"global": (4.55, 1.22, 1), "local": (41.67, 0.39, 4), "dreward": (41.00, 0.30, 3), "dvf": (17.17, 5.87, 2)},
    "B": {"global": (0.79, 0.28, 3), "local": (193.33, 3.22, 4), "dreward": (0.65, 0.57, 2), "dvf": (0.32, 0.07, 1)},
    "C": {"global": (72.33, 6.82, 2), "local": (115.50, 3.97, 4), "dreward": (90.00, 1.78, 3), "dvf": (None, None, 1)},
    "D": {"global": (0.72, 0.17, 3), "local": (113.00, 1.07, 4), "dreward": (0.32, 0.19, 2), "dvf": (None, None, 1)},
}


def ranks(means: dict[str, float]) -> dict[str, int]:
    """Rank 1 = lowest cost."""
    order = sorted(means, key=lambda a: means[a])
    return {a: i + 1 for i, a in enumerate(order)}


def table_markdown(table: dict[str, dict[str, dict]], oracle: dict[str, dict] | None = None) -> str:
    """Our Table 1 beside the paper's, with ranks, as markdown."""
    out = ["| grid | algorithm | ours: avg cost ± 95% CI | our rank | paper: avg cost ± 95% CI | paper rank |",
           "|---|---|---|---|---|---|"]
    for g, algs in table.items():
        means = {a: c["mean"] for a, c in algs.items() if c["mean"] is not None}
        rk = ranks(means)
        for a in ALGORITHMS:
            if a not in algs:
                continue
            c = algs[a]
            ci = f" ± {c['ci95']:.2f}" if c["ci95"] is not None else ""
            ours = f"{c['mean']:.2f}{ci}" if c["mean"] is not None else "-"
            pm, pci, prank = PAPER_TABLE.get(g, {}).get(a, (None, None, None))
            paper = "n/a" if pm is None else f"{pm:.2f} ± {pci:.2f}"
            out.append(f"| {g} | {ALGORITHM_NAMES[a]} | {ours} | {rk.get(a, '-')} | {paper} | {prank or '-'} |")
    if oracle:
        out += ["", "| grid | oracle best static setting | method | all resistors at minimum | random settings |",
                "|---|---|---|---|---|"]
        for g, o in oracle.items():
            out.append(f"| {g} | {o['best_cost']:.3f} | {o['method']} | {o['all_min_cost']:.3f} | "
                       f"{o['random_cost_mean']:.2f} ± {o['random_cost_std']:.2f} (sd) |")
    return "\n".join(out) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def costs_figure(grid: str, curves: np.ndarray, labels: list[str], stride: int, learn_steps: int,
                 oracle_cost: float | None = None):
    """Fig. 3-like, as a matplotlib Figure: cumulative evaluation cost per algorithm (mean over trials), log scale.

    A curve is drawn where it is above 0 (a log axis has no 0); an oracle bound of 0 is named in the legend.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    start = learn_steps // stride
    ticks = (np.arange(curves.shape[1] - start) + 1) * stride
    algs = [lab.split(":")[0] for lab in labels]
    for a in ALGORITHMS:
        rows = [k for k, x in enumerate(algs) if x == a]
        if not rows:
            continue
        base = curves[rows, start - 1][:, None] if start > 0 else 0.0
        mean = (curves[rows, start:] - base).mean(axis=0)
        ax.plot(ticks, np.where(mean > 0, mean, np.nan), label=ALGORITHM_NAMES[a])
    if oracle_cost is not None and oracle_cost > 0:
        ax.plot(ticks, oracle_cost * ticks, "k:", label="oracle bound")
    elif oracle_cost is not None:
        ax.plot([], [], " ", label="oracle bound: 0 (not on a log axis)")
    ax.set_yscale("log")
    ax.set_xlabel("time into the evaluation phase (ticks)")
    ax.set_ylabel("cumulative cost (V, summed over ticks)")
    ax.set_title(f"Grid {grid}: cumulative cost in evaluation (mean over trials)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=8, frameon=False)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def plot_costs(path: Path, grid: str, curves: np.ndarray, labels: list[str], stride: int, learn_steps: int,
               oracle_cost: float | None = None) -> Path:
    """Write costs_figure(...) to a PNG."""
    plt = _plt()
    fig = costs_figure(grid, curves, labels, stride, learn_steps, oracle_cost)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plural(n: int, one: str, many: str | None = None) -> str:
    """'1 provider', '3 providers'."""
    return f"{n} {one if n == 1 else many or one + 's'}"


# Node symbols of a drawing: marker, colour and area (points^2) at full scale.
GRID_STYLE = {"D": ("o", "#8fb3d9", 420), "C": ("s", "#f2c38b", 320), "P": ("^", "#9ed49e", 420)}
Spot = tuple[tuple[float, float], tuple[float, float], str, str]  # anchor (data), offset (points), ha, va


class _Placer:
    """Puts labels, one at a time, at the best free spot of their candidates (checked in display pixels).

    A spot is free if its box stays inside the figure and overlaps no symbol and no label placed before;
    among the free ones the placer prefers those that cover fewer lines, then the earlier ones.
    """

    def __init__(self, fig, segments_px: np.ndarray, margin_px: float = 1.5):
        self.renderer = fig.canvas.get_renderer()
        self.fig_box = fig.bbox
        self.boxes: list[tuple[float, float, float, float]] = []
        self.margin = margin_px
        # points along every line, to count the lines a label's box would cover
        t = np.linspace(0.0, 1.0, 21)[None, :, None]
        a, b = segments_px[:, None, :2], segments_px[:, None, 2:]
        self.line_pts = a + t * (b - a)  # (L, 21, 2)

    def block(self, box: tuple[float, float, float, float]) -> None:
        """Mark a box (x0, y0, x1, y1) as taken: a symbol or a title."""
        self.boxes.append(box)

    def _free(self, b) -> bool:
        m, f = self.margin, self.fig_box
        if b.x0 < f.x0 + m or b.y0 < f.y0 + m or b.x1 > f.x1 - m or b.y1 > f.y1 - m:
            return False
        return not any(b.x0 - m < x1 and x0 < b.x1 + m and b.y0 - m < y1 and y0 < b.y1 + m
                       for x0, y0, x1, y1 in self.boxes)

    def _lines_covered(self, b, own: int | None) -> int:
        p = self.line_pts
        inside = ((p[..., 0] > b.x0) & (p[..., 0] < b.x1) & (p[..., 1] > b.y0) & (p[..., 1] < b.y1)).any(axis=1)
        if own is not None:
            inside[own] = False
        return int(inside.sum())

    def _put(self, text, spot: Spot):
        anchor, offset, ha, va = spot
        text.xy = anchor
        text.xyann = offset
        text.set_ha(ha)
        text.set_va(va)
        return text.get_window_extent(self.renderer)

    def place(self, text, spots: list[Spot], own_line: int | None = None, smallest: float = 4.5) -> bool:
        """Move `text` (an annotation, offset in points) to its best free spot; shrink its font while none is.

        Returns False when no spot is free even at the smallest font: the label then sits at its first
        spot regardless (and the figure's overlap test fails).
        """
        while True:
            best, best_score = None, None
            for k, spot in enumerate(spots):
                b = self._put(text, spot)
                if not self._free(b):
                    continue
                score = 3 * self._lines_covered(b, own_line) + k / len(spots)
                if best_score is None or score < best_score:
                    best, best_score = k, score
                    if score == 0:
                        break
            if best is not None or text.get_fontsize() <= smallest:
                break
            text.set_fontsize(text.get_fontsize() - 0.5)
        b = self._put(text, spots[0 if best is None else best])
        self.boxes.append((b.x0, b.y0, b.x1, b.y1))
        return best is not None


def _around(at: tuple[float, float], r: float) -> list[Spot]:
    """Spots beside a symbol of radius r (points) at `at`: right, above and below right, above, below, left..."""
    d = r * 0.75
    ring = [((r, 0), "left", "center"), ((d, d), "left", "bottom"), ((d, -d), "left", "top"),
            ((0, r), "center", "bottom"), ((0, -r), "center", "top"), ((-r, 0), "right", "center"),
            ((-d, d), "right", "bottom"), ((-d, -d), "right", "top")]
    return [(at, (dx * s, dy * s), ha, va) for s in (1.0, 1.7, 2.6) for (dx, dy), ha, va in ring]


def _along(p0: np.ndarray, p1: np.ndarray, normal_pt: np.ndarray) -> list[Spot]:
    """Spots for a line's id: on the line (its box is white) from the middle outwards, then to either side."""
    spots = []
    for off in (0.0, 7.0, -7.0, 12.0, -12.0):
        for f in (0.5, 0.4, 0.6, 0.3, 0.7, 0.22, 0.78):
            at = p0 + f * (p1 - p0)
            spots.append(((float(at[0]), float(at[1])), tuple(off * normal_pt), "center", "center"))
    return spots


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from point p (or p[k]) to each segment a[k]-b[k]."""
    d = b - a
    t = np.clip(((p - a) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-12), 0.0, 1.0)
    return np.hypot(*(a + t[:, None] * d - p).T)


def _clear_leaves(grid: Grid, xy: np.ndarray) -> np.ndarray:
    """Move a laid-out city or provider off any other line or symbol it sits on, to a free side of its distributor.

    The tree layout puts every city below right of its distributor, which can be on the line to a child.
    """
    xy = xy.copy()
    a_idx, b_idx = grid.line_a, grid.line_b
    sides = [(0.9, -0.9), (-0.9, -0.9), (0.9, 0.9), (-0.9, 0.9), (1.27, 0.0), (-1.27, 0.0), (0.0, -1.27), (0.0, 1.27)]
    for li in np.flatnonzero(b_idx >= grid.n_dist):
        leaf, owner = int(b_idx[li]), int(a_idx[li])

        def clearance(p: np.ndarray, leaf=leaf, owner=owner, li=li) -> float:
            others = np.arange(len(a_idx)) != li
            near_lines = _seg_dist(p, xy[a_idx[others]], xy[b_idx[others]]).min(initial=np.inf)
            nodes = np.delete(np.arange(len(xy)), leaf)
            near_nodes = np.hypot(*(xy[nodes] - p).T).min(initial=np.inf)
            # its own line must not pass by another symbol either
            q = xy[np.setdiff1d(nodes, [owner])]
            near_own = _seg_dist(q, np.broadcast_to(xy[owner], q.shape), np.broadcast_to(p, q.shape)).min(
                initial=np.inf)
            return min(near_lines, near_nodes / 2, near_own)

        if clearance(xy[leaf]) >= 0.45:
            continue
        spots = [xy[owner] + np.array(s) for s in sides]
        xy[leaf] = max(spots, key=clearance)
    return xy


def _grid_title(grid: Grid) -> str:
    """'Grid C: 8 distributors (circles), 5 cities (squares), 3 providers (triangles)', in agreeing numbers."""
    def shape(n: int, word: str) -> str:
        return word if n == 1 else word + "s"

    return (f"Grid {grid.name}: {_plural(grid.n_dist, 'distributor')} ({shape(grid.n_dist, 'circle')}), "
            f"{_plural(grid.n_city, 'city', 'cities')} ({shape(grid.n_city, 'square')}), "
            f"{_plural(grid.n_prov, 'provider')} ({shape(grid.n_prov, 'triangle')})")


def _grid_canvas(xy: np.ndarray):
    """A figure and axes for nodes at xy: one scale on both axes, room for labels and a title; and that scale.

    The scale is in inches per unit of xy (at most 0.8, less where the drawing would pass 14 x 20 inches).
    """
    plt = _plt()
    pad = 1.0  # units of room around the nodes for their labels
    lo, hi = xy.min(axis=0) - pad, xy.max(axis=0) + pad
    span = hi - lo
    title_in = 0.5
    ppu = min(0.8, 14.0 / span[0], 20.0 / span[1])
    w_in, h_in = max(span[0] * ppu, 6.4), max(span[1] * ppu, 2.6) + title_in
    fig = plt.figure(figsize=(w_in, h_in), dpi=110)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0 - title_in / h_in))
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - w_in / ppu / 2, mid[0] + w_in / ppu / 2)
    ax.set_ylim(mid[1] - (h_in - title_in) / ppu / 2, mid[1] + (h_in - title_in) / ppu / 2)
    ax.axis("off")
    return fig, ax, ppu


def grid_xy(grid: Grid) -> np.ndarray:
    """(buses, 2) where a grid's drawing puts each bus: the file's positions where it has them all, else a tree."""
    from plant.generate import grid_layout

    names = grid.bus_names
    if all(n in grid.positions for n in names):
        return np.array([grid.positions[n] for n in names], dtype=float)
    pos = grid_layout(grid)
    return _clear_leaves(grid, np.array([pos[n] for n in names], dtype=float))


def grid_figure(grid: Grid):
    """Fig. 2-like drawing of a grid, as a matplotlib Figure: providers, distributors, cities, line ids.

    One scale on both axes, from the file's positions where it has them all, else a tree layout
    (generated and imported feeders). Each label goes beside its symbol, or along its line, where it
    overlaps no other label and no symbol (tests/test_figures.py checks this on every shipped grid).
    """
    names = grid.bus_names
    xy = grid_xy(grid)
    fig, ax, ppu = _grid_canvas(xy)
    scale = ppu / 0.8  # symbols and fonts shrink with the drawing
    t = ax.set_title(_grid_title(grid), fontsize=8)
    renderer = fig.canvas.get_renderer()
    if t.get_window_extent(renderer).width > fig.bbox.width - 10:
        t.set_text(t.get_text().replace(", ", ",\n", 1))
    for a, b in zip(grid.line_a.tolist(), grid.line_b.tolist(), strict=True):
        ax.plot(xy[[a, b], 0], xy[[a, b], 1], "-", color="0.4", lw=1.2, zorder=1)
    px = ax.transData.transform(xy)
    placer = _Placer(fig, np.hstack([px[grid.line_a], px[grid.line_b]]))
    placer.block(tuple(t.get_window_extent(renderer).extents))
    kinds = ["D" if i < grid.n_dist else "C" if i < grid.n_unknown else "P" for i in range(len(names))]
    radius_pt = {}
    for kind, (marker, colour, size) in GRID_STYLE.items():
        idx = [i for i, k in enumerate(kinds) if k == kind]
        if idx:
            s = size * scale**2
            ax.scatter(xy[idx, 0], xy[idx, 1], marker=marker, s=s, c=colour, edgecolors="k", linewidths=1.0,
                       zorder=2)
            radius_pt[kind] = (np.sqrt(s) + 1.0) / 2  # half the marker's side and its edge
            half = radius_pt[kind] * fig.dpi / 72
            for i in idx:
                placer.block((px[i, 0] - half, px[i, 1] - half, px[i, 0] + half, px[i, 1] + half))
    _label_grid(grid, ax, placer, xy, px, [radius_pt[k] for k in kinds], 7.0 if scale > 0.9 else 6.5)
    return fig


def _label_grid(grid: Grid, ax, placer: _Placer, xy: np.ndarray, px: np.ndarray, radius_pt: list[float],
                font: float) -> None:
    """Node labels first, each beside its own symbol; then the line ids, along their lines."""
    for i, n in enumerate(grid.bus_names):
        label = n
        if grid.n_dist <= i < grid.n_unknown:
            label += f" {grid.city_v_des_volt[i - grid.n_dist]:g} V"
        elif i >= grid.n_unknown:
            label += f" {grid.provider_volt[i - grid.n_unknown]:g} V"
        ann = ax.annotate(label, tuple(xy[i]), xytext=(0, 0), textcoords="offset points", fontsize=font,
                          zorder=3, bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.3})
        placer.place(ann, _around(tuple(xy[i]), radius_pt[i] + 1.0))
    for li, (a, b) in enumerate(zip(grid.line_a.tolist(), grid.line_b.tolist(), strict=True)):
        d = px[b] - px[a]
        u = d / max(float(np.hypot(*d)), 1e-9)
        ann = ax.annotate(str(grid.line_ids[li]), (0, 0), xytext=(0, 0), textcoords="offset points",
                          fontsize=font - 0.5, color="0.25", zorder=3, bbox={"fc": "white", "ec": "none", "pad": 0.5})
        placer.place(ann, _along(xy[a], xy[b], np.array([-u[1], u[0]])), own_line=li)


def draw_grid(path: Path, grid: Grid) -> Path:
    """Write grid_figure(grid) to a PNG."""
    plt = _plt()
    fig = grid_figure(grid)
    fig.savefig(path, dpi=fig.dpi)
    plt.close(fig)
    return path


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run algorithms x trials on one grid with the in-process engine."""
    from dvf.engine.experiment import run_experiment
    from dvf.results import format_table, summarize, write_summary
    from plant.grid import load_grid

    cfg = flags.experiment_config(args)
    grid = load_grid(args.grid)  # validate before spawning workers
    if args.agent:
        return _experiment_agents(args, cfg, grid)
    with flags.cluster(args) as cluster:
        records, curves, wall = run_experiment(cfg, [args.grid], cfg.algorithms, cfg.protocol.trials,
                                               workers=None if cluster else flags.workers(args),
                                               show_progress=not args.quiet, cluster=cluster)
    path = write_summary(Path(args.out), cfg, records, wall, curves)
    print(format_table(summarize(records), cfg.algorithms))
    steps = len(records) * cfg.protocol.total_steps
    print(f"{len(records)} runs, {steps} run-ticks in {wall:.1f} s ({steps / wall:,.0f} run-ticks/s); wrote {path}")
    return 0


def _experiment_agents(args: argparse.Namespace, cfg, grid) -> int:
    """`dvf experiment --agent`: the agents' trials in process (dvf/engine/agents.py), the same table and summary."""
    from dvf.config import agents_label, check_algorithm
    from dvf.engine.agents import run_agent_trials
    from dvf.errors import UsageError
    from dvf.results import format_table, summarize, write_summary

    if args.cluster:
        raise UsageError("--agent runs on the local pool: leave out --cluster")
    algorithm = check_algorithm(args.algorithms or "dvf")
    pairs = flags.agent_pairs(args.agent, grid.distributors)
    label = agents_label(algorithm, pairs)
    say = None if args.quiet else (lambda line: print(f"{label}: {line}", file=sys.stderr, flush=True))
    records, faults, calls, wall = run_agent_trials(str(grid.source), cfg, algorithm, pairs, cfg.protocol.trials,
                                                    flags.workers(args), args.tick_timeout, args.on_agent_fault, say)
    timing = {k: round(1e6 * s / n, 2) for k, (n, s) in calls.items() if n}
    path = write_summary(Path(args.out), cfg, records, wall, extra={
        "agents": [list(p) for p in pairs], "agent_faults": faults, "agent_call_us": timing})
    print(format_table(summarize(records), [label]))
    for line in faults:
        print(line)
    print("agent µs per call: " + ", ".join(f"{k} {v:g}" for k, v in timing.items()))
    steps = len(records) * cfg.protocol.total_steps
    print(f"{len(records)} runs, {steps} run-ticks in {wall:.1f} s ({steps / wall:,.0f} run-ticks/s); wrote {path}")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    """Run the paper's whole experiment on all grids and write Table 1, Fig. 3 and Fig. 2 likes."""
    from dvf.engine.experiment import run_experiment
    from dvf.results import format_table, summarize, write_summary
    from plant.grid import load_grid
    from plant.oracle import oracle

    cfg = flags.experiment_config(args)
    given = [g.strip() for g in args.grids.split(",")] if args.grids else list(cfg.grids)
    loaded = {g.name: g for g in map(load_grid, given)}  # results and files carry each grid's name
    grids = list(loaded)
    out = Path(args.out)
    with flags.cluster(args) as cluster:  # connected before --out is made: an unreachable one leaves nothing
        out.mkdir(parents=True, exist_ok=True)
        records, curves, wall = run_experiment(cfg, [str(g.source) for g in loaded.values()], cfg.algorithms,
                                               cfg.protocol.trials, workers=None if cluster else flags.workers(args),
                                               show_progress=not args.quiet, cluster=cluster)
    orc = {g: asdict(oracle(loaded[g])) for g in grids}
    write_summary(out, cfg, records, wall, curves, extra={"oracle": orc})
    table = summarize(records)
    (out / "table.md").write_text(table_markdown(table, orc))
    for g in grids:
        labels = [f"{r.algorithm}:{r.trial}" for r in records if r.grid == g]
        plot_costs(out / f"fig3_{g}.png", g, curves[g], labels, 100, cfg.protocol.learn_steps,
                          orc[g]["best_cost"])
        draw_grid(out / f"grid_{g}.png", loaded[g])
    print(format_table(table, cfg.algorithms))
    print(f"wrote {out / 'table.md'}, {out / 'summary.json'}, fig3_*.png and grid_*.png in {wall:.1f} s")
    return 0


def _add_batch(p: argparse.ArgumentParser, out: str, writes: str) -> None:
    """The flags of an in-process batch of runs: protocol, --algorithms, --out, --workers, --cluster, --quiet."""
    p.add_argument("--algorithms", help="comma list of global,local,dreward,dvf (default all)")
    flags.add_protocol(p)
    flags.add_out(p, "DIR", f"directory for {writes} (default {out})", default=out)
    flags.add_workers(p)
    flags.add_cluster(p)
    flags.add_quiet(p)


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf experiment` and `dvf table`."""
    p = flags.add_command(
        sub, "experiment", "algorithms x trials on one grid, in process",
        "Runs every algorithm (global reward, local, distributed reward, distributed value function) for "
        "--trials trials on one grid with the in-process engine, over local worker processes or a Dask "
        "cluster's workers (--cluster), and prints the "
        "evaluation cost of each with its 95% confidence interval. It writes summary.json (every run's "
        "record and cost curve) into --out.",
        ["dvf experiment --grid B --trials 10",
         "dvf experiment --grid C --algorithms dvf,local --learn-steps 3000 --eval-steps 1000 --quiet"])
    p.add_argument("--grid", required=True, help=flags.GRID_HELP)
    _add_batch(p, "runs/experiment", "summary.json")
    flags.add_agent_flags(p)
    p.add_argument("--tick-timeout", dest="tick_timeout", type=float, default=5.0,
                   help="with --agent: seconds an agent's call may take before it is out (default 5)")
    p.set_defaults(func=cmd_experiment)

    p = flags.add_command(
        sub, "table", "the paper's Table 1 on all grids, with plots",
        "The paper's whole experiment: every algorithm on grids A-D (or --grids), in process, beside the "
        "paper's figures and each grid's oracle bound, on local worker processes or a Dask cluster "
        "(--cluster). It writes into --out: table.md (Table 1 with ranks), "
        "summary.json, fig3_GRID.png (cumulative evaluation cost, like the paper's Fig. 3) and "
        "grid_GRID.png (each grid's drawing, like Fig. 2).",
        ["dvf table --out runs/table",
         "dvf table --grids A,B --trials 2 --learn-steps 3000 --eval-steps 1000 --out runs/table-small"])
    p.add_argument("--grids", help="comma list of grids (default A,B,C,D)")
    _add_batch(p, "runs/table", "table.md, summary.json, fig3_*.png and grid_*.png")
    p.set_defaults(func=cmd_table)
