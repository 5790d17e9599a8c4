"""Pure DC kernels: nodal assembly and solve, arbitration of requests, resistor moves (batched)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.grid import Grid


@dataclass(frozen=True, eq=False)
class Circuit:
    """Index arrays for assembling the nodal equations G v = i of a grid, built once."""

    n_unknown: int  # distributors + cities
    n_bus: int  # all buses, providers last
    r0_ohm: float
    n_levels: int
    provider_volt: np.ndarray  # (P,) V
    ground_s: np.ndarray  # (n_unknown,) S, city loads to ground
    diag_lines: np.ndarray  # (n_unknown, max_deg) line index incident to each bus, L = padding
    offdiag_flat: np.ndarray  # (2 * L_dd,) flat (row, col) positions of -g for unknown-unknown lines
    offdiag_line: np.ndarray  # (2 * L_dd,) the line of each position
    feed_lines: np.ndarray  # (n_unknown, max_feed) provider line into each bus, L = padding
    feed_volt: np.ndarray  # (n_unknown, max_feed) provider voltage on that line, 0 for padding
    line_a: np.ndarray  # (L,) bus
    line_b: np.ndarray  # (L,) bus
    level_s: np.ndarray  # (n_levels,) S, conductance of each resistor level, 1 / (r0 * 2**k)


def circuit(grid: Grid) -> Circuit:
    """Precompute the assembly index arrays of a grid."""
    n_u, n_lines = grid.n_unknown, grid.n_lines
    ground = np.zeros(n_u)
    ground[grid.n_dist:] = 1.0 / grid.city_r_load_ohm
    inc: list[list[int]] = [[] for _ in range(n_u)]
    feed: list[list[tuple[int, float]]] = [[] for _ in range(n_u)]
    off_flat, off_line = [], []
    for li, (a, b) in enumerate(zip(grid.line_a.tolist(), grid.line_b.tolist(), strict=True)):
        inc[a].append(li)
        if b < n_u:
            inc[b].append(li)
            off_flat += [a * n_u + b, b * n_u + a]
            off_line += [li, li]
        else:
            feed[a].append((li, float(grid.provider_volt[b - n_u])))
    max_deg = max(len(x) for x in inc)
    max_feed = max(1, max(len(x) for x in feed))
    diag_lines = np.full((n_u, max_deg), n_lines, dtype=np.int64)
    feed_lines = np.full((n_u, max_feed), n_lines, dtype=np.int64)
    feed_volt = np.zeros((n_u, max_feed))
    for i in range(n_u):
        diag_lines[i, : len(inc[i])] = inc[i]
        for j, (li, volt) in enumerate(feed[i]):
            feed_lines[i, j], feed_volt[i, j] = li, volt
    return Circuit(
        n_unknown=n_u,
        n_bus=n_u + grid.n_prov,
        r0_ohm=grid.physics.r0_ohm,
        n_levels=grid.physics.n_levels,
        provider_volt=grid.provider_volt.copy(),
        ground_s=ground,
        diag_lines=diag_lines,
        offdiag_flat=np.array(off_flat, dtype=np.int64),
        offdiag_line=np.array(off_line, dtype=np.int64),
        feed_lines=feed_lines,
        feed_volt=feed_volt,
        line_a=grid.line_a.copy(),
        line_b=grid.line_b.copy(),
        level_s=(1.0 / grid.physics.r0_ohm) * np.exp2(-np.arange(grid.physics.n_levels, dtype=np.float64)),
    )


def line_conductance_s(c: Circuit, level: np.ndarray) -> np.ndarray:
    """(B, L) conductance in siemens of resistor levels (B, L): 1 / (r0 * 2**k)."""
    return c.level_s[np.asarray(level)]


def assemble(c: Circuit, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodal conductance matrices (B, n, n) and injected currents (B, n) for levels (B, L).

    Sums run in a fixed order, element by element, so that a batch of one gives bit-for-bit the
    same matrix as the same row of a larger batch (the two engines must agree exactly).
    """
    b_sz, n_lines = level.shape
    n = c.n_unknown
    g_pad = np.zeros((b_sz, n_lines + 1))  # column L is padding
    g = g_pad[:, :n_lines]
    g[...] = c.level_s[level]
    diag = np.broadcast_to(c.ground_s, (b_sz, n)).copy()
    for j in range(c.diag_lines.shape[1]):
        diag += g_pad[:, c.diag_lines[:, j]]
    rhs = np.zeros((b_sz, n))
    for j in range(c.feed_lines.shape[1]):
        rhs += g_pad[:, c.feed_lines[:, j]] * c.feed_volt[:, j]
    gm = np.zeros((b_sz, n * n))
    gm[:, np.arange(n) * (n + 1)] = diag
    gm[:, c.offdiag_flat] = -g[:, c.offdiag_line]
    return gm.reshape(b_sz, n, n), rhs


def solve(c: Circuit, level: np.ndarray) -> np.ndarray:
    """Bus voltages (B, n_bus) in volts for resistor levels (B, L); providers at their fixed voltage."""
    level = np.atleast_2d(level)
    gm, rhs = assemble(c, level)
    v_u = np.linalg.solve(gm, rhs[..., None])[..., 0]
    v_p = np.broadcast_to(c.provider_volt, (level.shape[0], c.provider_volt.size))
    return np.concatenate([v_u, v_p], axis=1)


def kcl_residual_a(c: Circuit, level: np.ndarray, v_bus: np.ndarray) -> np.ndarray:
    """(B, n_unknown) net current in amperes leaving each unknown bus; zero at a solution."""
    g = line_conductance_s(c, np.atleast_2d(level))
    i_line = g * (v_bus[:, c.line_a] - v_bus[:, c.line_b])  # a -> b
    out = v_bus[:, : c.n_unknown] * c.ground_s
    np.add.at(out.T, c.line_a, i_line.T)
    mask = c.line_b < c.n_unknown
    np.add.at(out.T, c.line_b[mask], -i_line.T[mask])
    return out


def line_views(view_line: np.ndarray, n_lines: int) -> np.ndarray:
    """(L, 2) the views (requests) that act on each line; the view count V pads a missing second."""
    out = np.full((n_lines, 2), view_line.size, dtype=np.int64)
    for v, li in enumerate(view_line.tolist()):
        out[li, 0 if out[li, 0] == view_line.size else 1] = v
    return out


def arbitrate(requests: np.ndarray, lines_views: np.ndarray) -> np.ndarray:
    """(B, L) resistor moves from per-view requests (B, V) in {-1, 0, +1}.

    A distributor-distributor line has two requests; the paper's table equals sign(r1 + r2).
    """
    req = np.concatenate([requests, np.zeros((requests.shape[0], 1), dtype=requests.dtype)], axis=1)
    return np.sign(req[:, lines_views[:, 0]] + req[:, lines_views[:, 1]])


def move(level: np.ndarray, change: np.ndarray, n_levels: int) -> np.ndarray:
    """Resistor levels after halve (-1) / double (+1) moves; moves past the ends do nothing."""
    return np.clip(level + change, 0, n_levels - 1)
