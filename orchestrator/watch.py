"""`dvf watch`: a live terminal view of a running grid from any host; it only subscribes."""

from __future__ import annotations

import sys
import time

from dvf import wire
from dvf.service import Service, Stop, install_signal_handlers
from dvf.transport import TransportConfig


class View:
    """What the watcher has seen of one run."""

    def __init__(self) -> None:
        self.alive: dict[str, set[str]] = {}
        self.values: dict[str, tuple[int, float]] = {}
        self.costs: list[tuple[float, int, float]] = []  # (arrival, tick, cost)
        self.last_event = ""

    def render(self, run: str) -> str:
        """The view as text."""
        now = time.monotonic()
        recent = [c for c in self.costs if now - c[0] < 5.0]
        rate = (recent[-1][1] - recent[0][1]) / max(1e-9, recent[-1][0] - recent[0][0]) if len(recent) > 1 else 0.0
        tick, cost = (self.costs[-1][1], self.costs[-1][2]) if self.costs else (None, None)
        avg = sum(c[2] for c in self.costs[-300:]) / len(self.costs[-300:]) if self.costs else None
        lines = [f"run {run}: tick {tick}, {rate:,.0f} ticks/s, cost {cost if cost is None else f'{cost:.3f}'}, "
                 f"mean of the last 300 ticks {avg if avg is None else f'{avg:.3f}'}"]
        for who in sorted(self.alive):
            up = "up  " if self.alive[who] else "DOWN"
            v = self.values.get(who.split("/")[-1])
            lines.append(f"  {who:<28} {up}  {'' if v is None else f'V = {v[1]:9.3f} at tick {v[0]}'}")
        if self.last_event:
            lines.append(f"  last event: {self.last_event}")
        return "\n".join(lines)


def main(tc: TransportConfig, run: str, seconds: float | None = None) -> int:
    """Show the run until Ctrl-C (or for `seconds`); returns an exit code."""
    install_signal_handlers()
    view = View()
    keys = wire.Keys(run)
    tty = sys.stdout.isatty()
    end = None if seconds is None else time.monotonic() + seconds
    try:
        with Service(tc, run, "watch", "watch") as svc:
            svc.subscribe(keys.cost, "cost")
            svc.subscribe(keys.nb("*"), "nb")
            svc.subscribe(keys.log_all, "log")
            svc.watch_liveliness(keys.alive_all)
            shown = 0.0
            while end is None or time.monotonic() < end:
                item = svc.get(0.1)
                if item is not None:
                    _take(svc, keys, view, item)
                if time.monotonic() - shown > 0.5:
                    shown = time.monotonic()
                    text = view.render(run)
                    print(("\x1b[H\x1b[2J" if tty else "") + text + ("" if tty else "\n"), flush=True)
    except Stop:
        pass
    return 0


def _take(svc: Service, keys: wire.Keys, view: View, item) -> None:
    if item.tag == "alive":
        try:
            role, ident, inst = keys.parse_alive(item.key)
        except wire.WireError:
            return
        if role == "watch":
            return
        live = view.alive.setdefault(f"{role}/{ident}", set())
        (live.discard if item.delete else live.add)(inst)
    elif item.tag == "cost":
        m = svc.accept(item, wire.Cost, "plant")
        if m is not None:
            now = time.monotonic()
            view.costs += [(now, m.tick + k, c) for k, c in enumerate(m.costs)]
            view.costs = view.costs[-4000:]
    elif item.tag == "nb":
        m = svc.accept(item, wire.Neighbour, "@key")
        if m is not None:
            view.values[m.sender] = (m.tick, m.value)
    elif item.tag == "log":
        m = svc.accept(item, wire.Log, "@key")
        if m is not None and m.event not in ("ready",):
            view.last_event = f"{m.event} from {m.sender} at tick {m.tick}"
