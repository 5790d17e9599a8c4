"""A third party's Zenoh session that watches a run badly: `python -m tests.observer ENDPOINT MODE KEY HOW SECONDS`.

HOW is `never` (a subscriber with zenoh's default handler, a FIFO of 256, never read: a paused debugger or a
frozen dashboard) or `slow` (a callback that sleeps 50 ms per sample: a slow printing client). It prints
`linked` once it has a link, then how many samples reached it, and ends with os._exit after SECONDS, as a
crashed client would, without closing its session.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import zenoh

SLOW_S = 0.05  # s a slow observer spends on each sample


def main(endpoint: str, mode: str, key: str, how: str, seconds: float) -> None:
    """Subscribe to `key` through `endpoint` as a `mode` session, behave as `how` for `seconds`, then vanish."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    seen = [0]
    lock = threading.Lock()
    if how == "never":
        sub = session.declare_subscriber(key)
    elif how == "slow":
        def on_sample(_: zenoh.Sample) -> None:
            with lock:
                seen[0] += 1
            time.sleep(SLOW_S)

        sub = session.declare_subscriber(key, on_sample)
    else:
        raise SystemExit(f"observer: HOW is never or slow, not {how!r}")
    deadline = time.monotonic() + 10.0
    while not (session.info.peers_zid() or session.info.routers_zid()):
        if time.monotonic() > deadline:
            raise SystemExit(f"observer: no link to {endpoint} within 10 s")
        time.sleep(0.01)
    print("linked", flush=True)
    time.sleep(seconds)  # the misbehaviour itself: not reading, or reading slowly
    if how == "never":
        while sub.try_recv() is not None:
            seen[0] += 1
    print(f"samples {seen[0]}", flush=True)
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], float(sys.argv[5]))
