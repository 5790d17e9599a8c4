"""Shared fixtures: small grids written on the fly, and helpers."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest


def write_grid(tmp_path: Path, body: str, name: str = "g") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(textwrap.dedent(body))
    return p


@pytest.fixture
def grid_file(tmp_path):
    def make(body: str, name: str = "g") -> Path:
        return write_grid(tmp_path, body, name)

    return make


CHAIN3 = """
name = "chain3"
[[providers]]
id = "P"
volt = 100.0
[[distributors]]
id = "D0"
[[distributors]]
id = "D1"
[[cities]]
id = "C"
v_des_volt = 80.0
r_load_ohm = 20.0
[[lines]]
id = 0
a = "P"
b = "D0"
[[lines]]
id = 1
a = "D0"
b = "D1"
[[lines]]
id = 2
a = "D1"
b = "C"
"""
