"""Pure DC kernels: nodal assembly and solve, arbitration of requests, resistor moves (batched)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.grid import Grid


@dataclass(frozen=True, eq=False)
class Circuit:
    """Index arrays for the nodal equations G v = i of a grid, built once.

    Only distributor voltages are unknowns: a city hangs on one distributor through one line, so
    its line and load in series are one conductance to ground, and its voltage follows by the
    divider rule. That halves the system on the paper's grids at no loss of exactness.
    """

    n_dist: int  # unknowns of the solve
    n_unknown: int  # distributors + cities: buses with a computed voltage
    n_bus: int  # all buses, providers last
    r0_ohm: float
    n_levels: int
    provider_volt: np.ndarray  # (P,) V
    diag_lines: np.ndarray  # (N, max_deg) line index incident to each distributor, L = padding
    offdiag_flat: np.ndarray  # (2 * L_dd,) flat (row, col) positions of -g for distributor-distributor lines
    offdiag_line: np.ndarray  # (2 * L_dd,) the line of each position
    feed_lines: np.ndarray  # (N, max_feed) provider line into each distributor, L = padding
    feed_volt: np.ndarray  # (N, max_feed) provider voltage on that line, 0 for padding
    city_line: np.ndarray  # (C,) the line of each city
    city_owner: np.ndarray  # (C,) the distributor of each city
    city_series_s: np.ndarray  # (C, n_levels) S, line and load in series, per level of the line
    city_ratio: np.ndarray  # (C, n_levels) V_city / V_distributor, per level of the line
    line_a: np.ndarray  # (L,) bus
    line_b: np.ndarray  # (L,) bus
    line_level_s: np.ndarray  # (L, n_levels) S, conductance of each line at each level, 1 / (r0_line * 2**k)
    line_index: np.ndarray  # (L,) 0..L-1, to pick each line's own conductance of a level
    city_load_s: np.ndarray  # (C,) S
    tree: TreePlan | None = None  # the radial solve's plan, where it is used (see solve)


@dataclass(frozen=True, eq=False)
class TreePlan:
    """Elimination order of a forest of distributors: leaves first, one wave per depth, then back up.

    Each wave k lists distributors at one depth (`node`), their parents (`parent`) and the lines to
    them (`line`); a parent gathers its children's terms in a fixed order (np.subtract.at), so a
    batch of one gives the same bits as a row of a larger batch.
    """

    roots: np.ndarray  # (R,) one distributor per component, eliminated last
    waves: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]  # (node, parent, line), deepest first


# Distributors from which a forest of them is solved by elimination along the tree instead of a dense
# LU: O(N) per run instead of O(N^3) (bench/scale.py measures the crossover).
TREE_SOLVE_MIN_DIST = 24


def tree_plan(grid: Grid) -> TreePlan | None:
    """The radial solve's plan if the distributors and their lines form a forest, else None."""
    n = grid.n_dist
    dd = [(li, int(a), int(b)) for li, (a, b) in enumerate(zip(grid.line_a, grid.line_b, strict=True)) if b < n]
    nbrs: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for li, a, b in dd:
        nbrs[a].append((b, li))
        nbrs[b].append((a, li))
    depth, parent, pline, roots = [-1] * n, [-1] * n, [-1] * n, []
    for r in range(n):
        if depth[r] >= 0:
            continue
        roots.append(r)
        depth[r], todo = 0, [r]
        for x in todo:
            for y, li in nbrs[x]:
                if depth[y] < 0:
                    depth[y], parent[y], pline[y] = depth[x] + 1, x, li
                    todo.append(y)
    if len(dd) != n - len(roots):  # a cycle: not a forest
        return None
    waves = []
    for d in range(max(depth), 0, -1):
        node = np.array([i for i in range(n) if depth[i] == d], dtype=np.int64)
        waves.append((node, np.array([parent[i] for i in node], dtype=np.int64),
                      np.array([pline[i] for i in node], dtype=np.int64)))
    return TreePlan(np.array(roots, dtype=np.int64), tuple(waves))


def circuit(grid: Grid) -> Circuit:
    """Precompute the assembly index arrays of a grid."""
    n, n_u, n_lines = grid.n_dist, grid.n_unknown, grid.n_lines
    line_level_s = (1.0 / grid.line_r0_ohm[:, None]) * np.exp2(-np.arange(grid.physics.n_levels, dtype=np.float64))
    load_s = 1.0 / grid.city_r_load_ohm
    inc: list[list[int]] = [[] for _ in range(n)]
    feed: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    off_flat, off_line = [], []
    city_line = np.zeros(grid.n_city, dtype=np.int64)
    for li, (a, b) in enumerate(zip(grid.line_a.tolist(), grid.line_b.tolist(), strict=True)):
        inc[a].append(li)
        if b < n:
            inc[b].append(li)
            off_flat += [a * n + b, b * n + a]
            off_line += [li, li]
        elif b < n_u:
            city_line[b - n] = li
        else:
            feed[a].append((li, float(grid.provider_volt[b - n_u])))
    max_deg = max(len(x) for x in inc)
    max_feed = max(1, max(len(x) for x in feed))
    diag_lines = np.full((n, max_deg), n_lines, dtype=np.int64)
    feed_lines = np.full((n, max_feed), n_lines, dtype=np.int64)
    feed_volt = np.zeros((n, max_feed))
    for i in range(n):
        diag_lines[i, : len(inc[i])] = inc[i]
        for j, (li, volt) in enumerate(feed[i]):
            feed_lines[i, j], feed_volt[i, j] = li, volt
    g_l = line_level_s[city_line]  # (C, n_levels) each city's line
    return Circuit(
        n_dist=n,
        n_unknown=n_u,
        n_bus=n_u + grid.n_prov,
        r0_ohm=grid.physics.r0_ohm,
        n_levels=grid.physics.n_levels,
        provider_volt=grid.provider_volt.copy(),
        diag_lines=diag_lines,
        offdiag_flat=np.array(off_flat, dtype=np.int64),
        offdiag_line=np.array(off_line, dtype=np.int64),
        feed_lines=feed_lines,
        feed_volt=feed_volt,
        city_line=city_line,
        city_owner=grid.city_owner.copy(),
        city_series_s=g_l * load_s[:, None] / (g_l + load_s[:, None]),
        city_ratio=g_l / (g_l + load_s[:, None]),
        line_a=grid.line_a.copy(),
        line_b=grid.line_b.copy(),
        line_level_s=line_level_s,
        line_index=np.arange(n_lines),
        city_load_s=load_s,
        tree=tree_plan(grid) if n >= TREE_SOLVE_MIN_DIST else None,
    )


def line_conductance_s(c: Circuit, level: np.ndarray) -> np.ndarray:
    """(B, L) conductance in siemens of resistor levels (B, L): 1 / (r0 * 2**k)."""
    return c.line_level_s[c.line_index, np.asarray(level)]


def assemble(c: Circuit, level: np.ndarray, in_service: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nodal conductance matrices (B, N, N) over distributors and injected currents (B, N) for levels (B, L).

    Sums run in a fixed order, element by element, so that a batch of one gives bit-for-bit the
    same matrix as the same row of a larger batch (the two engines must agree exactly).
    """
    diag, rhs, g = assemble_parts(c, level, in_service)
    b_sz, n = rhs.shape
    gm = np.zeros((b_sz, n * n))
    gm[:, np.arange(n) * (n + 1)] = diag
    gm[:, c.offdiag_flat] = -g[:, c.offdiag_line]
    return gm.reshape(b_sz, n, n), rhs


def assemble_parts(c: Circuit, level: np.ndarray,
                   in_service: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nodal system's diagonal (B, N), injected currents (B, N) and line conductances (B, L)."""
    b_sz, n_lines = level.shape
    n = c.n_dist
    g_pad = np.zeros((b_sz, n_lines + 1))  # column L is padding
    g = g_pad[:, :n_lines]
    g[...] = c.line_level_s[c.line_index, level]
    if in_service is not None:
        g *= in_service  # an open line conducts nothing
    g_diag = g_pad.copy()
    if c.city_line.size:
        g_diag[:, c.city_line] = c.city_series_s[np.arange(c.city_line.size), level[:, c.city_line]]
        if in_service is not None:
            g_diag[:, c.city_line] *= in_service[c.city_line]
    diag = g_diag[:, c.diag_lines[:, 0]]
    for j in range(1, c.diag_lines.shape[1]):
        diag += g_diag[:, c.diag_lines[:, j]]
    rhs = np.zeros((b_sz, n))
    for j in range(c.feed_lines.shape[1]):
        rhs += g_pad[:, c.feed_lines[:, j]] * c.feed_volt[:, j]
    return diag, rhs, g


def solve_tree(plan: TreePlan, diag: np.ndarray, rhs: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Distributor voltages (B, N) of a forest's nodal system by elimination leaves first, then back up.

    Eliminating a leaf k into its parent p (line conductance g): d_p -= g^2 / d_k, b_p += g b_k / d_k;
    then v_root = b_root / d_root and v_k = (b_k + g v_p) / d_k. No fill, no pivoting (the matrix is
    an M-matrix: diagonally dominant, fed at every component).
    """
    d, b = diag.copy(), rhs.copy()
    for node, parent, line in plan.waves:
        gk = g[:, line]
        dk = d[:, node]
        np.subtract.at(d, (slice(None), parent), gk * gk / dk)
        np.add.at(b, (slice(None), parent), gk * b[:, node] / dk)
    v = np.empty_like(b)
    v[:, plan.roots] = b[:, plan.roots] / d[:, plan.roots]
    for node, parent, line in reversed(plan.waves):
        v[:, node] = (b[:, node] + g[:, line] * v[:, parent]) / d[:, node]
    return v


def solve(c: Circuit, level: np.ndarray, in_service: np.ndarray | None = None) -> np.ndarray:
    """Bus voltages (B, n_bus) in volts for resistor levels (B, L): distributors, cities, providers.

    `in_service` (L,) is 1 for closed lines and 0 for open ones (a city on an open line gets 0 V).
    """
    level = np.atleast_2d(level)
    b_sz = level.shape[0]
    v = np.empty((b_sz, c.n_bus))
    if c.tree is not None:
        v[:, : c.n_dist] = solve_tree(c.tree, *assemble_parts(c, level, in_service))
    else:
        gm, rhs = assemble(c, level, in_service)
        v[:, : c.n_dist] = np.linalg.solve(gm, rhs[..., None])[..., 0]
    if c.city_line.size:
        ratio = c.city_ratio[np.arange(c.city_line.size), level[:, c.city_line]]
        if in_service is not None:
            ratio = ratio * in_service[c.city_line]
        v[:, c.n_dist : c.n_unknown] = v[:, c.city_owner] * ratio
    v[:, c.n_unknown :] = c.provider_volt
    return v


def kcl_residual_a(c: Circuit, level: np.ndarray, v_bus: np.ndarray) -> np.ndarray:
    """(B, n_unknown) net current in amperes leaving each unknown bus; zero at a solution."""
    g = line_conductance_s(c, np.atleast_2d(level))
    i_line = g * (v_bus[:, c.line_a] - v_bus[:, c.line_b])  # a -> b
    out = np.zeros((v_bus.shape[0], c.n_unknown))
    out[:, c.n_dist :] = v_bus[:, c.n_dist : c.n_unknown] * c.city_load_s
    np.add.at(out.T, c.line_a, i_line.T)
    mask = c.line_b < c.n_unknown
    np.add.at(out.T, c.line_b[mask], -i_line.T[mask])
    return out


def views_on_line(view_line: np.ndarray, n_lines: int) -> np.ndarray:
    """(L, 2) the views (requests) that act on each line; the view count V pads a missing second."""
    out = np.full((n_lines, 2), view_line.size, dtype=np.int64)
    for v, li in enumerate(view_line.tolist()):
        out[li, 0 if out[li, 0] == view_line.size else 1] = v
    return out


def arbitrate(requests: np.ndarray, views_on_line: np.ndarray) -> np.ndarray:
    """(B, L) resistor moves from per-view requests (B, V) in {-1, 0, +1}.

    A distributor-distributor line has two requests; the paper's table equals sign(r1 + r2).
    """
    req = np.concatenate([requests, np.zeros((requests.shape[0], 1), dtype=requests.dtype)], axis=1)
    return np.sign(req[:, views_on_line[:, 0]] + req[:, views_on_line[:, 1]])


def move(level: np.ndarray, change: np.ndarray, n_levels: int) -> np.ndarray:
    """Resistor levels after halve (-1) / double (+1) moves; moves past the ends do nothing."""
    return np.clip(level + change, 0, n_levels - 1)
