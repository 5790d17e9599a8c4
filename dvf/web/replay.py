"""A run's files for the web view: events.jsonl into a Model (the history or a whole run), summary.json's figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

from dvf.web.state import Model, bad_counts, describe, dropped


class EventsFile:
    """events.jsonl read from where the last read stopped: only complete lines, each once."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.tick = 0  # the last cost event's tick: when an event without a tick (join, leave) happened

    def read(self) -> list[dict]:
        """The events written since the last read (no model touched: it may run in another thread)."""
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return []
        end = data.rfind(b"\n") + 1  # a last line still being written is left for the next read
        self.offset += end
        out = []
        for line in data[:end].splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if isinstance(e, dict):
                out.append(e)
        return out

    def feed(self, model: Model, events: list[dict]) -> None:
        """Hand events read to `model`, in order."""
        for e in events:
            self._feed(model, e)

    def read_into(self, model: Model) -> int:
        """Feed the events written since the last read to `model`; how many there were."""
        events = self.read()
        self.feed(model, events)
        return len(events)

    def _feed(self, model: Model, e: dict) -> None:
        kind, at = e.get("event"), finite(e.get("time"))
        if kind == "cost" and isinstance(e.get("tick"), int):
            self.tick = e["tick"]
            cost = e.get("cost")
            model.on_costs(e["tick"], [float("nan") if cost is None else cost],
                           {e["tick"]: e["held"]} if e.get("held") else None, now=0.0)
        elif kind in ("join", "leave"):
            who = f"{e.get('role')}/{e.get('id')}"
            model.procs[who] = kind == "join"
            model.event(kind, who, self.tick, instance=str(e.get("instance", "")), at=at)
        elif kind == "bye" and bad_counts(e.get("bad")):
            model.event("bad", str(e.get("who", "")), self.tick, dropped(bad_counts(e["bad"])), at=at)
        elif isinstance(kind, str):
            tick = e.get("tick") if isinstance(e.get("tick"), int) else self.tick
            data = {k: v for k, v in e.items() if k not in ("time", "event", "who", "tick")}
            if kind == "topology":
                model.open_lines = [int(x) for x in data.get("open_lines", [])]
            model.event(kind, str(e.get("who", "")), tick, describe(kind, data), at=at)


def run_event(run_dir: Path) -> dict | None:
    """The `run` event that opens events.jsonl (grid, algorithm, steps), or None."""
    try:
        with (run_dir / "events.jsonl").open() as f:
            first = json.loads(f.readline())
    except (OSError, ValueError):
        return None
    return first if isinstance(first, dict) and first.get("event") == "run" else None


def final_figures(run_dir: Path) -> dict | None:
    """summary.json's figures of the run, or None if it has none (it was stopped, or failed)."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        run = summary["runs"][0]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None
    return {"eval_avg_cost": finite(run.get("eval_avg_cost")), "learn_avg_cost": finite(run.get("learn_avg_cost")),
            "ticks_per_second": finite(summary.get("ticks_per_second")),
            "wall_seconds": finite(summary.get("wall_seconds")), "held_ticks": finite(summary.get("held_ticks")),
            "cost_series_sha256": str(run.get("cost_series_sha256") or ""),
            "may_differ": [str(m) for m in summary.get("may_differ_from_clean_run") or []]}


def finite(x) -> float | int | None:
    """A number from a file as it is if finite, else None (a page's JSON has no NaN)."""
    return x if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) else None
