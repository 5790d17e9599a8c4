"""Real feeders (`dvf import`): the shipped 33-bus grid is what the importer writes, and it solves like the feeder."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from plant import feeders, physics
from plant.grid import GridError, load_grid
from tests.helpers import DVF, ROOT

pn = pytest.importorskip("pandapower.networks", reason="the importer's tests need the `grids` extra (pandapower)")


def test_the_shipped_33_bus_grid_is_what_dvf_import_writes(tmp_path):
    out = tmp_path / "case33bw.toml"
    p = subprocess.run([*DVF, "import", "--network", "case33bw", "--out", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert out.read_text() == (ROOT / "configs" / "grids" / "case33bw.toml").read_text()


def test_the_33_bus_mapping_and_an_independent_solve_of_the_raw_feeder():
    """Our solve of the imported grid equals a nodal solve built here from pandapower's own tables."""
    net = pn.case33bw()
    g = load_grid("case33bw")
    assert (g.n_dist, g.n_city, g.n_prov) == (32, 32, 1)  # bus 0 is the external grid, on one line
    assert g.n_lines == 1 + 31 + 32  # the provider line, the 31 other lines in service, a line per city
    assert physics.circuit(g).tree is not None  # radial: the five tie lines are open
    # Independent model: buses 1..32 unknown, bus 0 at 1 pu; each loaded bus has its load (V_n^2 / P)
    # in series with the city line (CITY_LINE_SHARE of it) to ground; the lines at their resistances.
    vn = float(net.bus.vn_kv.iloc[0])
    n = len(net.bus)
    gm = np.zeros((n, n))
    for r in net.line.itertuples():
        if r.in_service:
            a, b, cond = int(r.from_bus), int(r.to_bus), 1.0 / (r.r_ohm_per_km * r.length_km / r.parallel)
            gm[a, a] += cond
            gm[b, b] += cond
            gm[a, b] -= cond
            gm[b, a] -= cond
    for r in net.load.itertuples():
        gm[int(r.bus), int(r.bus)] += 1.0 / ((vn**2 / r.p_mw) * (1 + feeders.CITY_LINE_SHARE))
    unknown = np.arange(1, n)
    v_pu = np.linalg.solve(gm[np.ix_(unknown, unknown)], -gm[unknown, 0] * 1.0)
    ours = physics.solve(physics.circuit(g), np.zeros((1, g.n_lines), dtype=np.int64))[0]
    for bus in unknown:
        assert abs(ours[g.node_index(f"D{bus}")] / 100.0 - v_pu[bus - 1]) < 1e-9
    assert 0.94 < v_pu.min() < 0.95  # resistive, constant-impedance loads: the far end a little below 0.95 pu


def test_feeders_the_importer_cannot_map_are_one_line():
    f = feeders.Feeder("x", 10.0, (0, 1), ((0, 1, 0.5),), ((1, 0.1),), ((0, 1.0), (1, 1.0)))
    with pytest.raises(GridError, match="2 external grids"):
        feeders.feeder_doc(f)
    with pytest.raises(GridError, match="desired voltage 2"):
        feeders.feeder_doc(f, v_des_pu=2.0)
    with pytest.raises(GridError, match="has resistance 0"):
        feeders.feeder_doc(feeders.Feeder("y", 10.0, (0, 1), ((0, 1, 0.0),), ((1, 0.1),), ((0, 1.0),)))
    p = subprocess.run([*DVF, "import", "--network", "no_such_feeder"], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and p.stderr.strip() == ("dvf import: error: pandapower.networks has no network "
                                                      "'no_such_feeder'; try case33bw")
