"""The web view's model of one run: what the watcher has seen, as one snapshot for a new page and deltas after.

It is fed in the server's event loop (decoded wire messages of a live run, or a finished run's files) and
knows nothing of Zenoh or HTTP. Every flush builds the view (a few dicts of plain values) and sends only the
entries that differ from the last flush's, so a page gets a few small messages a second whatever the tick rate.
"""

from __future__ import annotations

import math
import time
from array import array
from collections import deque

CHART_POINTS = 600  # buckets of the cost chart, whatever the run's length
EVENTS_KEPT = 5000  # events a page can list and replay; the oldest dropped (joins and leaves are few)
# A live node held by the plant this recently, or silent this long while the run ticks (or for 3 ticks, on a
# run slower than 3 ticks a second), is "holding".
HOLDING_AFTER_S = 1.0
RATE_WINDOW_S = 5.0  # s of ticks the tick rate is taken over
# Kinds of event a page lists: membership, recovery and faults. Per-tick and routine ones (cost, checkpoint,
# ready, waiting) would bury them.
SHOWN = frozenset({"join", "leave", "restore", "timeout", "bad", "rewind", "skipped", "joined", "neighbour-left",
                   "neighbour-joined", "holding", "rolled-back", "hold", "rollback", "duplicate", "refused",
                   "start-timeout", "resend", "phase", "topology", "done"})


def rounded(x: float | None) -> float | None:
    """The number to 5 significant digits (None stays None): what a page shows, and no delta for noise below it."""
    return None if x is None or not math.isfinite(x) else float(f"{x:.5g}")


def _diff(old: dict, new: dict) -> dict:
    """The entries of `new` that are not in `old` as they are."""
    return {k: v for k, v in new.items() if old.get(k, ()) != v}


class Model:
    """What a page shows of one run: the drawing's live values, progress, the cost chart, events, final figures."""

    def __init__(self, scene: dict, status: str = "connecting") -> None:
        self.scene = scene
        self.learn, total = int(scene["learn_steps"]), int(scene["learn_steps"]) + int(scene["eval_steps"])
        self.total = max(1, total)
        self.bucket = max(1, math.ceil(self.total / CHART_POINTS))
        self.costs = array("d", [math.nan]) * self.total  # each tick's cost, NaN until it is seen
        self.dists = [n["id"] for n in scene["nodes"] if n["kind"] == "D"]
        self.city_of_line = {ln["id"]: ln["b"] for ln in scene["lines"] if ln["kind"] == "C"}
        self.status, self.note = status, ""
        self.tick: int | None = None
        self.oracle: dict | None = None
        self.final: dict | None = None
        self.nodes: dict[str, dict] = {d: {} for d in self.dists}  # v, r, vt, a, at, vo, ot, last, held_at
        self.levels: dict[int, tuple[int, int]] = {}  # line id -> (tick, level)
        self.volts: dict[str, tuple[int, float]] = {}  # city -> (tick, V)
        self.open_lines: list[int] = []
        self.procs: dict[str, bool] = {}  # "role/id" -> holds a token
        self.recovering: set[str] = set()  # processes that said holding (exact recovery) and not yet rolled back
        self.events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self._event_keys: set[tuple] = set()
        self._events_sent = 0  # events appended since the model began, of which the last flush had sent this many
        self._events_total = 0
        self._dirty: set[int] = set()  # chart buckets with a new cost since the last flush
        self._held: dict[int, set[str]] = {}  # bucket -> nodes held in one of its ticks
        self._avg: dict[int, float] = {}  # bucket -> its phase's mean cost up to its end (ended runs only)
        self._rate: deque[tuple[float, int]] = deque()
        self._ticks_per_s: float | None = None  # the tick rate of the last view
        self._sent: dict[str, dict] = {}

    # ---- what comes in ---------------------------------------------------------------------------
    def on_obs(self, node: str, tick: int, v_own: float, lines) -> None:
        """A node's observation from the plant: its own voltage, and each line's level and far-end voltage."""
        st = self.nodes.get(node)
        if st is None or tick < st.get("ot", -1):
            return
        st["ot"], st["vo"] = tick, v_own
        for lid, v_other, level in lines:
            if tick >= self.levels.get(lid, (-1, 0))[0]:
                self.levels[lid] = (tick, level)
            city = self.city_of_line.get(lid)
            if city is not None and tick >= self.volts.get(city, (-1, 0.0))[0]:
                self.volts[city] = (tick, v_other)

    def on_value(self, node: str, tick: int, value: float | None, reward: float | None,
                 now: float | None = None) -> None:
        """A node's neighbour message: V_i(x') and R_i."""
        st = self.nodes.get(node)
        if st is None:
            return
        st["last"] = time.time() if now is None else now
        if tick >= st.get("vt", -1):
            st["vt"], st["v"], st["r"] = tick, value, reward

    def on_request(self, node: str, tick: int, requests, now: float | None = None) -> None:
        """A node's requests (its action): -1 halve, 0 same, +1 double, one per line in ascending line id."""
        st = self.nodes.get(node)
        if st is None:
            return
        st["last"] = time.time() if now is None else now
        if tick >= st.get("at", -1):
            st["at"], st["a"] = tick, list(requests)

    def on_costs(self, tick: int, costs, held: dict | None = None, now: float | None = None) -> None:
        """Step costs of ticks tick, tick+1, ...; `held`: {tick: [nodes that missed it]}."""
        for k, c in enumerate(costs):
            t = tick + k
            if 0 <= t < self.total:
                self.costs[t] = c
                self._dirty.add(t // self.bucket)
                self.tick = t if self.tick is None else max(self.tick, t)
        when = time.time() if now is None else now
        for t, who in (held or {}).items():
            if 0 <= int(t) < self.total:
                self._held.setdefault(int(t) // self.bucket, set()).update(who)
                self._dirty.add(int(t) // self.bucket)
            for n in who:
                if n in self.nodes:
                    self.nodes[n]["held_at"] = when

    def on_member(self, who: str, live: bool, instance: str = "", new: bool = False) -> None:
        """A liveliness change: `who` ("role/id") holds a token or holds none any more."""
        was = self.procs.get(who)
        self.procs[who] = live
        if live and new:
            self.event("join", who, instance=instance)
        elif not live and was:
            self.event("leave", who, instance=instance)
            self.recovering.discard(who)

    def on_log(self, who: str, event: str, tick: int, data: dict) -> None:
        """An event a process logged (log/<role>/<id>)."""
        if event == "holding":
            self.recovering.add(who)
        elif event in ("rolled-back", "bye"):
            self.recovering.discard(who)
        if event == "topology":
            self.open_lines = [int(x) for x in data.get("open_lines", [])]
        if event == "bye" and bad_counts(data.get("bad")):
            self.event("bad", who, tick, dropped(bad_counts(data["bad"])))
        self.event(event, who, tick, describe(event, data))

    def event(self, kind: str, who: str = "", tick: int | None = None, text: str = "", instance: str = "",
              at: float | None = None) -> None:
        """Record one event a page lists (kinds outside SHOWN are dropped; a repeat of one already seen too)."""
        if kind not in SHOWN:
            return
        tick = self.tick if tick is None else tick
        key = (kind, who, instance) if instance else (kind, who, tick, text)
        if key in self._event_keys:
            return
        self._event_keys.add(key)
        self._events_total += 1
        self.events.append({"seq": self._events_total, "kind": kind, "who": who, "tick": tick, "text": text,
                            "time": round(time.time() if at is None else at, 3)})

    def finish(self, final: dict | None, status: str = "ended") -> None:
        """The run has ended: its figures (summary.json's), and each chart bucket's phase average so far."""
        self.status, self.final = status, final
        sums, counts = [0.0, 0.0], [0, 0]
        for b in range(math.ceil(self.total / self.bucket)):
            for t in range(b * self.bucket, min(self.total, (b + 1) * self.bucket)):
                c = self.costs[t]
                if not math.isnan(c):
                    ph = int(t >= self.learn)
                    sums[ph] += c
                    counts[ph] += 1
            ph = int(min(self.total, (b + 1) * self.bucket) - 1 >= self.learn)
            if counts[ph]:
                self._avg[b] = rounded(sums[ph] / counts[ph])

    # ---- what goes out ---------------------------------------------------------------------------
    def _node_view(self, d: str, now: float) -> dict:
        st = self.nodes[d]
        live = self.procs.get(f"node/{d}", False)
        last = st.get("last")
        quiet = max(HOLDING_AFTER_S, 3.0 / self._ticks_per_s) if self._ticks_per_s else HOLDING_AFTER_S
        silent = self.status == "live" and self.tick is not None and (last is None or now - last > quiet)
        held = now - st.get("held_at", -math.inf) < HOLDING_AFTER_S
        status = ("away" if not live else
                  "holding" if silent or held or f"node/{d}" in self.recovering else "up")
        return {"s": status, "last": None if last is None else round(last, 1), "v": rounded(st.get("v")),
                "r": rounded(st.get("r")), "vt": st.get("vt"), "a": st.get("a"), "at": st.get("at"),
                "vo": rounded(st.get("vo")), "ot": st.get("ot")}

    def _run_view(self, now: float) -> dict:
        if self.tick is not None:
            self._rate.append((now, self.tick))
        while len(self._rate) > 2 and now - self._rate[0][0] > RATE_WINDOW_S:
            self._rate.popleft()
        (t0, k0), (t1, k1) = (self._rate[0], self._rate[-1]) if self._rate else ((now, 0), (now, 0))
        if self.status == "live":
            self._ticks_per_s = (k1 - k0) / (t1 - t0) if t1 - t0 > 0.5 else None
        rate = self._ticks_per_s  # once the run has ended: its summary's rate, else the last one seen
        if self.final is not None and self.status != "live":
            rate = self.final.get("ticks_per_second")
        tick = self.tick
        left = None if tick is None else self.total - 1 - tick
        phase = None if tick is None else "learn" if tick < self.learn else "eval"
        return {"status": self.status, "note": self.note, "tick": tick, "total": self.total, "phase": phase,
                "rate": rounded(rate), "eta": round(left / rate, 1) if rate and left is not None else None,
                "oracle": self.oracle, "final": self.final, "bucket": self.bucket, "open": self.open_lines}

    def _bucket_view(self, b: int) -> list:
        """[mean cost of the bucket's ticks seen so far, how many, nodes held in it]."""
        vals = [c for c in self.costs[b * self.bucket: (b + 1) * self.bucket] if not math.isnan(c)]
        return [rounded(sum(vals) / len(vals)) if vals else None, len(vals), sorted(self._held.get(b, ()))]

    def view(self, now: float) -> dict[str, dict]:
        """Every section of the page as plain values (the chart and events apart: see snapshot and delta)."""
        return {
            "run": self._run_view(now),
            "nodes": {d: self._node_view(d, now) for d in self.dists},
            "lines": {str(lid): lv for lid, (_, lv) in self.levels.items()},
            "cities": {c: rounded(v) for c, (_, v) in self.volts.items()},
            "procs": {w: ("up" if live else "away") for w, live in sorted(self.procs.items())},
            "avg": {str(b): v for b, v in self._avg.items()},
        }

    def snapshot(self, now: float | None = None) -> dict:
        """Everything a new page needs: the scene, every section, the whole chart, the events kept.

        It leaves the deltas' baseline alone: the next delta, sent to every page, may repeat some of what
        this snapshot had (a page merges entries and skips events by their seq).
        """
        now = time.time() if now is None else now
        view = self.view(now)
        buckets = {str(b): self._bucket_view(b) for b in range(math.ceil(self.total / self.bucket))}
        chart = {b: v for b, v in buckets.items() if v[1]}
        return {"kind": "snapshot", "now": round(now, 3), "scene": self.scene, **view, "chart": chart,
                "events": list(self.events)}

    def delta(self, now: float | None = None) -> dict | None:
        """What changed since the last snapshot or delta (None if nothing did)."""
        now = time.time() if now is None else now
        view = self.view(now)
        out: dict = {sec: d for sec, vals in view.items() if (d := _diff(self._sent.get(sec, {}), vals))}
        self._sent = view
        if self._dirty:
            out["chart"] = {str(b): self._bucket_view(b) for b in sorted(self._dirty)}
            self._dirty.clear()
        new = self._events_total - self._events_sent
        if new:
            out["events"] = list(self.events)[-min(new, len(self.events)):]
            self._events_sent = self._events_total
        return {"kind": "delta", "now": round(now, 3), **out} if out else None


def bad_counts(bad) -> dict[str, int]:
    """A process's counts of dropped messages by reason (a bye's `bad`), the well-formed entries only."""
    if not isinstance(bad, dict):
        return {}
    return {str(k): v for k, v in bad.items() if isinstance(v, int) and not isinstance(v, bool) and v > 0}


def dropped(bad: dict[str, int]) -> str:
    """'dropped 3 bad messages in all (spoof 2, stale 1)'."""
    return f"dropped {sum(bad.values())} bad messages in all ({', '.join(f'{k} {v}' for k, v in sorted(bad.items()))})"


def describe(event: str, data: dict) -> str:
    """One line of an event's details for a page."""
    if event == "timeout":
        return f"went on without {', '.join(map(str, data.get('missing', []))) or 'a neighbour'}"
    if event == "restore":
        return f"from its checkpoint of tick {data.get('checkpoint_tick')}"
    if event in ("neighbour-left", "neighbour-joined"):
        return f"neighbour {data.get('neighbour')}"
    if event in ("rewind", "skipped"):
        return f"{data.get('ticks')} ticks"
    if event == "topology":
        return f"open lines {data.get('open_lines')}"
    if event == "phase":
        return f"{data.get('phase')} phase"
    if event in ("hold", "holding", "rolled-back", "rollback"):
        return f"epoch {data.get('epoch')}" + (f", back to tick {data['tick']}" if "tick" in data else "")
    if event == "start-timeout":
        return f"never seen: {', '.join(map(str, data.get('unseen', [])))}"
    return ""
