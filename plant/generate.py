"""Generated grids: chains, radial trees, meshes and rings of any size, scarce on purpose, deterministic from a seed."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dvf import rng
from plant import oracle, physics
from plant.grid import Grid, GridError, grid_from_dict

FAMILIES = ("chain", "tree", "mesh", "ring")
SHORT_VOLT = 0.5  # V the city nearest a provider lacks with every resistor at its minimum
MARGIN = (0.02, 0.08)  # every other city wants this share less than it gets at all-minimum (uniform draw)
GREEDY_LEVEL = 5  # the greedy node's lines towards the rest at the top level


@dataclass(frozen=True)
class GridSpec:
    """What to generate; `dvf gen` has one flag per field."""

    family: str = "tree"  # chain | tree | mesh | ring
    distributors: int = 16
    providers: int = 1
    city_share: float = 1.0  # share of distributors that serve a city (at least one does)
    branching: int = 2  # tree and mesh: children per distributor at most
    ties: int = 2  # mesh: tie lines added to the tree
    max_degree: int = 4  # lines per distributor at most (its table has up to 18**d x 3**d entries)
    seed: int = 0

    def check(self) -> None:
        """GridError (one line) for a spec no grid can meet."""
        if self.family not in FAMILIES:
            raise GridError(f"family {self.family!r}: use one of {', '.join(FAMILIES)}")
        if self.distributors < 1 or self.providers < 1:
            raise GridError("a grid needs at least one distributor and one provider")
        if not 0.0 < self.city_share <= 1.0:
            raise GridError(f"city share {self.city_share}: give a share in (0, 1]")
        if self.max_degree < 3:
            raise GridError(f"max degree {self.max_degree}: a distributor inside a feeder needs at least 3 lines "
                            f"(upstream, downstream, its city)")
        if self.branching < 1 or self.ties < 0 or self.seed < 0:
            raise GridError("branching must be >= 1, ties and seed >= 0")
        if self.providers > self.distributors:
            raise GridError(f"{self.providers} providers for {self.distributors} distributors: "
                            f"each provider feeds its own distributor")


def _uniforms(spec: GridSpec, what: int, n: int) -> np.ndarray:
    """N counter-based uniforms of the generator's stream `what` (no global RNG)."""
    return rng.uniform(spec.seed, 0, rng.Stream.GENERATE, what, np.arange(n))


def _topology(spec: GridSpec) -> list[tuple[int, int]]:
    """Distributor-distributor edges; D0 is the root of a tree (the provider's end of a feeder)."""
    n = spec.distributors
    if spec.family in ("chain", "ring"):
        edges = [(i - 1, i) for i in range(1, n)]
        if spec.family == "ring" and n >= 3:
            edges.append((n - 1, 0))
        return edges
    # A radial feeder: each new distributor hangs on an earlier one with a free slot, drawn uniformly.
    # Slots leave room for the city and for a provider or tie lines.
    cap = min(spec.branching, spec.max_degree - 2)
    children = [0] * n
    edges = []
    u = _uniforms(spec, 0, n)
    for i in range(1, n):
        free = [p for p in range(i) if children[p] < max(cap, 1)]
        p = free[min(int(u[i] * len(free)), len(free) - 1)]
        children[p] += 1
        edges.append((p, i))
    if spec.family == "mesh":
        edges += _ties(spec, edges)
    return edges


def _degrees(n: int, edges: list[tuple[int, int]]) -> list[int]:
    deg = [0] * n
    for a, b in edges:
        deg[a] += 1
        deg[b] += 1
    return deg


def _ties(spec: GridSpec, edges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Up to `ties` extra lines between distributors not yet joined, each end keeping a slot for its city."""
    n = spec.distributors
    deg, have = _degrees(n, edges), {frozenset(e) for e in edges}
    u = _uniforms(spec, 1, 2 * 64 * max(spec.ties, 1))
    out: list[tuple[int, int]] = []
    k = 0
    while len(out) < spec.ties and k + 1 < u.size:
        a, b = min(int(u[k] * n), n - 1), min(int(u[k + 1] * n), n - 1)
        k += 2
        if a != b and frozenset((a, b)) not in have and deg[a] < spec.max_degree - 1 and deg[b] < spec.max_degree - 1:
            out.append((min(a, b), max(a, b)))
            have.add(frozenset((a, b)))
            deg[a] += 1
            deg[b] += 1
    return out


def _depths(n: int, edges: list[tuple[int, int]]) -> list[int]:
    """Hops from D0 (breadth first)."""
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    depth, todo = [0] + [-1] * (n - 1), [0]
    for x in todo:
        for y in nbrs[x]:
            if depth[y] < 0:
                depth[y] = depth[x] + 1
                todo.append(y)
    return depth


def _layout(n: int, edges: list[tuple[int, int]], depth: list[int], leaf_gap: float = 2.0) -> list[tuple[float, float]]:
    """A tree layout: depth down the page, each subtree over its own span of columns (leaves one apart)."""
    kids: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        lo, hi = (a, b) if depth[a] < depth[b] else (b, a)
        if depth[hi] == depth[lo] + 1 and not any(hi in k for k in kids):
            kids[lo].append(hi)
    x: list[float] = [0.0] * n
    nxt = [0.0]

    def place(v: int) -> None:
        for c in kids[v]:
            place(c)
        if kids[v]:
            x[v] = (x[kids[v][0]] + x[kids[v][-1]]) / 2
        else:
            x[v] = nxt[0]
            nxt[0] += leaf_gap  # room for the city beside it
    place(0)
    return [(x[i], -2.0 * depth[i]) for i in range(n)]


def grid_layout(grid: Grid) -> dict[str, tuple[float, float]]:
    """Positions for a drawing of any grid: distributors as a tree, cities and providers beside theirs.

    The tree grows from the first provider's distributor, depth down the page, each subtree over its
    own columns (a mesh's tie lines simply cross).
    """
    n = grid.n_dist
    edges = [(int(a), int(b)) for a, b in zip(grid.line_a, grid.line_b, strict=True) if b < n]
    fed = grid.line_a[grid.line_b >= grid.n_unknown]
    root = int(fed[0]) if fed.size else 0
    order = [root, *[i for i in range(n) if i != root]]  # renumber so the root is 0
    new = {old: k for k, old in enumerate(order)}
    redges = [(new[a], new[b]) for a, b in edges]
    xy = _layout(n, redges, _depths(n, redges), leaf_gap=3.5)  # room for a city's label too
    pos = {grid.distributors[old]: xy[k] for old, k in new.items()}
    names = grid.bus_names
    for a, b in zip(grid.line_a.tolist(), grid.line_b.tolist(), strict=True):
        if b >= n:
            x, y = pos[names[a]]
            pos[names[b]] = (x + 0.9, y - 0.9) if b < grid.n_unknown else (x - 0.9, y + 0.9)
    return pos


def generate_doc(spec: GridSpec, name: str | None = None) -> dict:
    """The grid document (what load_grid parses) of `spec`, desired voltages not yet set (all 1 V)."""
    spec.check()
    n = spec.distributors
    edges = _topology(spec)
    deg = _degrees(n, edges)
    depth = _depths(n, edges)
    xy = _layout(n, edges, depth) if spec.family != "ring" else [
        (4.0 * math.cos(2 * math.pi * i / n), 4.0 * math.sin(2 * math.pi * i / n)) for i in range(n)]
    # Providers: P0 on D0, the others on the distributors farthest from it (a feeder fed from both ends).
    order = sorted(range(n), key=lambda i: (-depth[i], i))
    fed = [0] + [i for i in order if i != 0 and deg[i] < spec.max_degree - 1][: spec.providers - 1]
    if len(fed) < spec.providers:
        raise GridError(f"no room for {spec.providers} providers within max degree {spec.max_degree}")
    for i in fed:
        deg[i] += 1
    # Cities: on every distributor (share 1), or on a share of them drawn without replacement, D0 first.
    want = max(1, round(spec.city_share * n))
    u = _uniforms(spec, 2, n)
    ranked = [0] + sorted(range(1, n), key=lambda i: (u[i], i))
    served = sorted([i for i in ranked if deg[i] < spec.max_degree][:want])
    lines, lid = [], 0

    def line(a: str, b: str) -> None:
        nonlocal lid
        lines.append({"id": lid, "a": a, "b": b})
        lid += 1

    for k, i in enumerate(fed):
        line(f"P{k}", f"D{i}")
    for a, b in edges:
        line(f"D{a}", f"D{b}")
    for k, i in enumerate(served):
        line(f"D{i}", f"C{k}")
    return {
        "name": name or f"{spec.family}{n}-s{spec.seed}",
        "description": f"generated: dvf gen --family {spec.family} --distributors {n} --providers {spec.providers} "
                       f"--city-share {spec.city_share:g} --branching {spec.branching} --ties {spec.ties} "
                       f"--max-degree {spec.max_degree} --seed {spec.seed}",
        "providers": [{"id": f"P{k}", "xy": [xy[i][0] - 1.0, xy[i][1] + 1.0]} for k, i in enumerate(fed)],
        "distributors": [{"id": f"D{i}", "xy": list(xy[i])} for i in range(n)],
        "cities": [{"id": f"C{k}", "v_des_volt": 1.0, "xy": [xy[i][0] + 1.0, xy[i][1] - 1.0]}
                   for k, i in enumerate(served)],
        "lines": lines,
    }


def greedy_levels(grid: Grid) -> np.ndarray:
    """(L,) the greedy setting: the distributor next to P0 puts its lines to other distributors at the top level."""
    root = int(grid.line_a[grid.line_b == grid.n_unknown][0])  # P0's distributor
    lv = np.zeros(grid.n_lines, dtype=np.int64)
    to_dist = (grid.line_b < grid.n_dist) & ((grid.line_a == root) | (grid.line_b == root))
    lv[to_dist] = min(GREEDY_LEVEL, grid.physics.n_levels - 1)
    return lv


def set_scarcity(doc: dict, spec: GridSpec) -> dict:
    """Desired voltages that make the grid scarce: all-minimum a little short, a greedy node starving the rest.

    The city with the highest all-minimum voltage wants SHORT_VOLT more than it gets; every other
    city a share in MARGIN less, so the slack exists but only a coordinated setting finds it.
    """
    g = grid_from_dict(doc)
    v = physics.solve(physics.circuit(g), np.zeros((1, g.n_lines), dtype=np.int64))[0]
    v_city = v[g.n_dist : g.n_unknown]
    top = int(np.argmax(v_city))
    u = _uniforms(spec, 3, g.n_city)
    margin = MARGIN[0] + (MARGIN[1] - MARGIN[0]) * u
    want = [_round_down(x) for x in (v_city * (1.0 - margin)).tolist()]
    want[top] = math.ceil((v_city[top] + SHORT_VOLT) * 10.0) / 10.0
    for c, w in zip(doc["cities"], want, strict=True):
        c["v_des_volt"] = w
    return doc


def _round_down(volt: float) -> float:
    """A desired voltage at or below `volt`: to 0.1 V, or to 3 significant digits where that would be 0.

    The far cities of a long chain get a few tens of mV at all-minimum; they must still want some.
    """
    tenths = math.floor(volt * 10.0) / 10.0
    if tenths > 0 or volt <= 0:
        return tenths
    digits = 2 - math.floor(math.log10(volt))
    return math.floor(volt * 10.0**digits) / 10.0**digits


@dataclass(frozen=True)
class Baselines:
    """What a generated grid's header states: costs per step of fixed settings and the oracle's best."""

    all_min: float
    greedy: float
    random_mean: float
    random_std: float
    best: float
    method: str


SEARCH_MAX_LINES = 160  # above this the header gives no search bound (`dvf oracle` finds one, slowly)


def baselines(grid: Grid, restarts: int | None = None, n_random: int = 1000) -> Baselines:
    """The all-minimum, greedy and random settings' costs, and the oracle's best (exact or a search bound).

    restarts None: 4 random restarts up to 40 lines, descent from all-minimum only up to SEARCH_MAX_LINES.
    """
    greedy = float(oracle.setting_costs(grid, greedy_levels(grid)[None])[0])
    if restarts is None and grid.n_lines > SEARCH_MAX_LINES:
        o = oracle.oracle(grid, restarts=0, n_random=n_random, search=False)
        return Baselines(o.all_min_cost, greedy, o.random_cost_mean, o.random_cost_std, math.nan, "not searched")
    if restarts is None:
        restarts = 4 if grid.n_lines <= 40 else 0
    o = oracle.oracle(grid, restarts=restarts, n_random=n_random)
    return Baselines(o.all_min_cost, greedy, o.random_cost_mean, o.random_cost_std, o.best_cost, o.method)


def to_toml(doc: dict, header: list[str]) -> str:
    """The grid file: header comment lines, then the document in the hand-made grids' layout."""
    def val(v) -> str:
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, float):
            text = f"{v:.12g}"  # twelve significant digits: small resistances keep their precision
            return text if any(c in text for c in ".en") else text + ".0"
        return str(v)

    out = [f"# {h}".rstrip() for h in header] + ["", f"name = {val(doc['name'])}",
                                                 f"description = {val(doc['description'])}"]
    for sect in ("providers", "distributors", "cities", "lines"):
        for e in doc[sect]:
            out.append(f"[[{sect}]]")
            out += [f"{k} = {val(v)}" for k, v in e.items()]
    return "\n".join(out) + "\n"


def baseline_lines(g: Grid, b: Baselines) -> list[str]:
    """The header lines of a grid's baselines and table sizes (generated and imported grids)."""
    sizes = ", ".join(f"{d} {s}x{a}" for d, s, a in zip(g.distributors, g.n_states.tolist(), g.n_actions.tolist(),
                                                         strict=True))
    bound = "" if b.method == "exhaustive" else " (a bound: no better setting was found)"
    best = (f"  best setting ({b.method})  {b.best:.3f}{bound}" if math.isfinite(b.best)
            else f"  best setting: not searched ({g.n_lines} lines; `dvf oracle` gives a bound)")
    return [
        "Measured with plant.oracle:",
        f"  every resistor at minimum        {b.all_min:.3f} per step",
        best,
        f"  greedy (P0's distributor's lines to the rest at level {GREEDY_LEVEL})  {b.greedy:.3f}",
        f"  random settings, mean            {b.random_mean:.3f} (sd {b.random_std:.1f})",
        f"Q tables (states x actions): {sizes}; table_entries {g.table_entries}.",
    ]


def generate(spec: GridSpec, name: str | None = None, restarts: int | None = None) -> tuple[str, Grid, Baselines]:
    """The grid file's text, its Grid and its baselines; deterministic from the spec."""
    doc = set_scarcity(generate_doc(spec, name), spec)
    g = grid_from_dict(doc)
    b = baselines(g, restarts=restarts)
    header = [
        f"Grid {g.name}: {doc['description']}.",
        f"{g.n_dist} distributors, {g.n_city} cities, {g.n_prov} providers, {g.n_lines} lines "
        f"(default physics: 100 V, r0 = 0.5 ohm, 20 ohm cities).",
        f"Scarcity: the city nearest a provider lacks {SHORT_VOLT} V at all-minimum; the others want "
        f"{100 * MARGIN[0]:g}-{100 * MARGIN[1]:g} % less than they get there.",
        "",
        *baseline_lines(g, b),
    ]
    return to_toml(doc, header), g, b
