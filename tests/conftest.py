"""Shared fixtures; the shared helpers (grids, paths, processes) are in tests/helpers.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import write_grid


@pytest.fixture
def grid_file(tmp_path):
    def make(body: str, name: str = "g") -> Path:
        return write_grid(tmp_path, body, name)

    return make
