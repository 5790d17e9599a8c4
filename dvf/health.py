"""Liveness by heartbeat file: a process touches it while connected; `python -m dvf.health` checks it.

Standard library only, so a container health probe costs a bare interpreter start.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

DEFAULT_MAX_AGE_S = 10.0  # s; five missed beats of one second each, plus slack for a busy host


class Heartbeat:
    """Touches `path` at most once per `every_s` seconds when `beat(connected)` is called."""

    def __init__(self, path: str | None, every_s: float = 1.0) -> None:
        self.path = Path(path) if path else None
        self.every_s = every_s
        self._next = 0.0

    def due(self) -> bool:
        """Whether a beat is due now (cheap: one clock read)."""
        return self.path is not None and time.monotonic() >= self._next

    def beat(self, connected: bool) -> None:
        """Record a beat if connected; a disconnected process lets its file go stale."""
        self._next = time.monotonic() + self.every_s
        if connected and self.path is not None:
            try:
                self.path.touch()
            except OSError:
                self.path = None  # an unwritable path must not take the process down


def age_s(path: str) -> float | None:
    """Seconds since the file was last touched, or None if it does not exist."""
    try:
        return max(0.0, time.time() - os.stat(path).st_mtime)
    except OSError:
        return None


def main(argv: list[str] | None = None) -> int:
    """`python -m dvf.health FILE [MAX_AGE_S]`: exit 0 if FILE was touched within MAX_AGE_S seconds."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or len(argv) > 2:
        print("usage: python -m dvf.health FILE [MAX_AGE_S]", file=sys.stderr)
        return 2
    max_age = float(argv[1]) if len(argv) == 2 else DEFAULT_MAX_AGE_S
    age = age_s(argv[0])
    if age is None:
        print(f"unhealthy: {argv[0]} does not exist (not connected yet)")
        return 1
    if age > max_age:
        print(f"unhealthy: no heartbeat for {age:.1f} s (limit {max_age:g} s): stuck or cut off")
        return 1
    print(f"healthy: heartbeat {age:.1f} s ago")
    return 0


if __name__ == "__main__":
    sys.exit(main())
