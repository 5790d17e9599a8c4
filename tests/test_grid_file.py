"""Grid files: every user error is refused with one line naming the file, the entry and the fix."""

import pytest

from plant.grid import PAPER_GRIDS, GridError, available_grids, load_grid
from tests.helpers import CHAIN3


def test_shipped_grids_load():
    assert available_grids() == [*PAPER_GRIDS, "case33bw", "sb-lv-rural1"]
    for name in available_grids():
        g = load_grid(name)
        assert g.n_dist >= 2 and g.n_city >= 1


CASES = {
    "unknown node": (CHAIN3.replace('b = "C"', 'b = "X"'), ["unknown node 'X'", "declare it"]),
    "provider on two lines": (CHAIN3 + '[[lines]]\nid = 3\na = "P"\nb = "D1"\n', ["provider 'P' is on two lines"]),
    "city on two lines": (CHAIN3 + '[[lines]]\nid = 3\na = "D0"\nb = "C"\n', ["city 'C' is on two lines"]),
    "component without provider": (
        CHAIN3 + '[[distributors]]\nid = "D9"\n[[distributors]]\nid = "D8"\n[[lines]]\nid = 7\na = "D9"\nb = "D8"\n',
        ["D8, D9 form a component with no provider"]),
    "level out of range": (CHAIN3.replace('b = "D1"', 'b = "D1"\nlevel = 9'), ["level 9 out of range", "0..5"]),
    "duplicate node id": (CHAIN3 + '[[cities]]\nid = "D0"\nv_des_volt = 1.0\n', ["duplicate id", "'D0'"]),
    "duplicate line id": (CHAIN3 + '[[lines]]\nid = 2\na = "D0"\nb = "D1"\n', ["duplicate line id"]),
    "wrong type": (CHAIN3.replace("v_des_volt = 80.0", 'v_des_volt = "high"'), ["'v_des_volt' must be float"]),
    "unknown key": (CHAIN3.replace("v_des_volt = 80.0", "v_des = 80.0"), ["unknown key 'v_des'"]),
    "missing key": (CHAIN3.replace("v_des_volt = 80.0", ""), ["missing 'v_des_volt'"]),
    "line between non-distributors": (
        CHAIN3 + '[[cities]]\nid = "C2"\nv_des_volt = 1.0\n[[lines]]\nid = 4\na = "P"\nb = "C2"\n',
        ["every line must touch a distributor"]),
    "self loop": (CHAIN3 + '[[lines]]\nid = 4\na = "D0"\nb = "D0"\n', ["to itself"]),
    "parallel lines": (CHAIN3 + '[[lines]]\nid = 4\na = "D1"\nb = "D0"\n', ["a second line between"]),
    "bad toml": ("[[lines]\n", ["not valid TOML"]),
    "lonely distributor": (CHAIN3 + '[[distributors]]\nid = "D7"\n', ["'D7' is on no line"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_grid_file_is_refused_with_one_clear_line(case, grid_file):
    body, needles = CASES[case]
    path = grid_file(body)
    with pytest.raises(GridError) as e:
        load_grid(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    for n in needles:
        assert n in msg


def test_unknown_grid_name_lists_the_choices():
    with pytest.raises(GridError, match="choose one of"):
        load_grid("Z")
