"""`dvf watch --web`: the page's model and server, and the page itself in a real headless Chromium.

The browser is Debian's `chromium`, driven over its DevTools protocol (a websocket, with aiohttp's client): no
driver binary whose version must match the browser's. Without chromium on PATH the browser tests skip and say
why. On a live `dvf up` of grid B the page shows every distributor and the tick advancing, a killed node goes
away within 2 s and comes back up once restarted; a finished run's page replays to its final cost; the server
ends cleanly on SIGTERM and drops a page that goes away. The 64-distributor feeder is in the slow tier.
DVF_WEB_SCREENSHOTS=DIR also copies the screenshots the tests take into DIR (docs/img for the docs).
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dvf.cli import watch
from dvf.cli.report import grid_figure
from dvf.web.replay import EventsFile, final_figures
from dvf.web.state import HOLDING_AFTER_S, Model
from plant.grid import load_grid
from tests.helpers import DVF, ROOT, dvf_up, pid_of, read_summary, start_up, started, stop_group, wait_until

RUN = "B-dvf-s0-t0"
CHROMIUM = next((p for p in (os.environ.get("DVF_CHROMIUM"), shutil.which("chromium"),
                             shutil.which("chromium-browser"), shutil.which("google-chrome")) if p), None)
needs_browser = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (Debian: apt-get install chromium; "
                                                            "make test installs it where apt-get works)")


def scene(grid: str = "B", learn: int = 1000, evals: int = 200) -> dict:
    return watch.scene_of(load_grid(grid), RUN, "dvf", learn, evals)


# ---- the drawing is dvf table's ---------------------------------------------------------------------


@pytest.mark.parametrize("grid", ["B", "D", "case33bw"])
def test_the_page_draws_every_bus_where_dvf_tables_grid_png_has_it(grid):
    """The scene's positions are those grid_figure (grid_X.png) plots: the file's (B, D) or the tree layout with
    its leaves moved clear (case33bw); every line is there once, and no two symbols overlap."""
    g = load_grid(grid)
    fig = grid_figure(g)
    drawn = sorted((round(float(x), 6), round(float(y), 6))
                   for c in fig.axes[0].collections for x, y in c.get_offsets())
    sc = watch.scene_of(g, RUN, "dvf", 10, 10)
    assert sorted((n["x"], n["y"]) for n in sc["nodes"]) == drawn
    assert sorted(ln["id"] for ln in sc["lines"]) == sorted(g.line_ids)
    xy = np.array([(n["x"], n["y"]) for n in sc["nodes"]])
    gaps = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + np.eye(len(xy)) * 1e9
    assert gaps.min() > 2.5 * sc["r"], "symbols (radius r, a square's half-diagonal 1.2 r) would touch"
    for n in (n for n in sc["nodes"] if n["kind"] == "D"):
        i = g.node_index(n["id"])
        assert (n["states"], n["actions"]) == (int(g.n_states[i]), int(g.n_actions[i]))


# ---- the model: a snapshot, then deltas --------------------------------------------------------------


def live_model() -> Model:
    m = Model(scene(), "live")
    for who in ("orchestrator/orchestrator", "plant/plant", "node/D0", "node/D1", "node/D2", "node/D3"):
        m.on_member(who, True, "i0", True)
    return m


def test_a_snapshot_then_only_what_changed():
    """A page gets everything once; a delta then holds only the entries that changed, and nothing when none did."""
    m, now = live_model(), 1000.0
    for d in ("D0", "D1", "D2", "D3"):
        m.on_value(d, 5, -1.5, -0.25, now=now)
    m.on_costs(0, [10.0, 20.0], now=now)
    snap = m.snapshot(now)
    assert set(snap["nodes"]) == {"D0", "D1", "D2", "D3"} and snap["chart"]["0"][:2] == [15.0, 2]
    assert [e["kind"] for e in snap["events"]] == ["join"] * 6
    first = m.delta(now)  # the baseline was the empty view: everything is new
    assert first is not None and set(first["nodes"]) == {"D0", "D1", "D2", "D3"}
    assert m.delta(now) is None, "nothing changed: no delta at all"
    m.on_value("D2", 6, -1.25, -0.5, now=now)
    m.on_obs("D1", 6, 95.0, [(2, 96.0, 3), (3, 79.25, 1), (4, 94.0, 0)])
    d = m.delta(now)
    assert set(d) == {"kind", "now", "nodes", "lines", "cities"}
    assert set(d["nodes"]) == {"D1", "D2"} and d["nodes"]["D2"]["v"] == -1.25 and d["nodes"]["D1"]["vo"] == 95.0
    assert d["lines"] == {"2": 3, "3": 1, "4": 0} and d["cities"] == {"C1": 79.25}  # line 3 is D1-C1
    m.on_costs(500, [1.0], {500: ["D3"]}, now=now)
    d = m.delta(now)
    b = str(500 // m.bucket)
    assert set(d["chart"]) == {b} and d["chart"][b] == [1.0, 1, ["D3"]] and d["run"]["tick"] == 500


def test_a_node_is_up_holding_or_away():
    """Up while it speaks; holding when silent for HOLDING_AFTER_S while the run ticks, or held by the plant, or in
    an exact recovery's hold; away once its token is gone."""
    m, now = live_model(), 1000.0
    m.on_costs(0, [1.0] * 10, now=now)
    for d in ("D0", "D1", "D2", "D3"):
        m.on_value(d, 9, 0.0, None, now=now)
    status = lambda t: {d: v["s"] for d, v in m.view(t)["nodes"].items()}  # noqa: E731
    assert set(status(now + 0.1).values()) == {"up"}
    m.on_request("D0", 10, [0, 1, -1], now=now + HOLDING_AFTER_S)
    m.on_costs(10, [1.0] * 500, {500: ["D2"]}, now=now + HOLDING_AFTER_S)  # a few hundred ticks a second
    m.on_log("node/D3", "holding", 1, {"epoch": 1, "snapshots": [0]})
    assert status(now + HOLDING_AFTER_S + 0.5) == {"D0": "up", "D1": "holding", "D2": "holding", "D3": "holding"}
    m.on_member("node/D1", False, "i0")
    assert status(now + HOLDING_AFTER_S + 0.5)["D1"] == "away"
    assert [e["kind"] for e in m.events][-2:] == ["holding", "leave"]


def test_a_finished_runs_files_replay_into_the_model(tmp_path):
    """events.jsonl gives every tick's cost, the held nodes and the joins and leaves at the tick they came;
    each chart bucket's phase average so far ends at the mean of the evaluation ticks; summary.json the figures."""
    learn, evals = 1000, 200
    costs = [100.0 - 0.05 * t for t in range(learn + evals)]
    lines = [{"time": 1.0, "event": "run", "run": RUN, "grid": "B", "algorithm": "dvf", "learn_steps": learn,
              "eval_steps": evals}, {"time": 1.0, "event": "join", "role": "node", "id": "D1", "instance": "a"}]
    for t, c in enumerate(costs):
        lines.append({"time": 2.0, "event": "cost", "tick": t, "cost": c, **({"held": ["D1"]} if t == 700 else {})})
        if t == 600:
            lines.append({"time": 2.0, "event": "leave", "role": "node", "id": "D1", "instance": "a"})
    (tmp_path / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines) + '{"time": 3.0, "eve')
    m = Model(scene("B", learn, evals))
    assert EventsFile(tmp_path / "events.jsonl").read_into(m) == len(lines), "the half-written last line waits"
    m.finish(final_figures(tmp_path), "replay")
    snap = m.snapshot()
    assert [(e["kind"], e["tick"]) for e in snap["events"]] == [("join", 0), ("leave", 600)]
    assert snap["run"]["tick"] == learn + evals - 1 and snap["run"]["final"] is None  # no summary.json
    assert snap["chart"][str(700 // m.bucket)][2] == ["D1"]
    last = str(math.ceil((learn + evals) / m.bucket) - 1)
    assert snap["avg"][last] == pytest.approx(np.mean(costs[learn:]), rel=1e-4)
    (tmp_path / "summary.json").write_text(json.dumps({"ticks_per_second": 300.0, "runs": [
        {"eval_avg_cost": 1.5, "learn_avg_cost": 2.5, "cost_series_sha256": "ab" * 32}]}))
    assert final_figures(tmp_path)["eval_avg_cost"] == 1.5


class Unjoined(watch.Service):
    """A service that subscribes to nothing (no session): its inbox is filled by hand."""

    def subscribe(self, key: str, tag: str) -> None:
        pass

    def watch_liveliness(self, key: str, tag: str = "alive") -> None:
        pass


def test_what_comes_off_the_wire_reaches_the_model_and_bad_messages_become_events(tmp_path):
    """A live page's feed hands each message to the model by its kind (a group's batch entry by entry); one that
    breaks the contract is dropped and listed as a `bad` event with its key and reason, and so is a bye's count."""
    wire = watch.wire
    m = live_model()
    target = watch.Target(RUN, ("tcp/127.0.0.1:1",), "peer")
    feed = watch.WebFeed(m, watch.TransportConfig(), target, None)
    svc = Unjoined(watch.TransportConfig(), RUN, "watch", "watch", inbox=feed.inbox)
    feed.route(svc)
    feed.svc = svc
    keys = wire.Keys(RUN)
    good = [(keys.nb("D1"), wire.make(wire.Neighbour, RUN, 7, "D1", value=-2.5, reward=-0.5)),
            (keys.reqs("D2-D3"), wire.make(wire.Requests, RUN, 7, "D2-D3", nodes=("D2", "D3"),
                                           lines=((4, 5, 6), (6, 7)), requests=((1, 0, -1), (0, 1)))),
            (keys.cost, wire.make(wire.Cost, RUN, 0, "plant", costs=(3.0, 4.0), held={})),
            (keys.log("node", "D0"), wire.make(wire.Log, RUN, 9, "D0", event="bye", data={"bad": {"spoof": 2}}))]
    bad = [(keys.nb("D0"), wire.make(wire.Neighbour, RUN, 7, "D1", value=1.0, reward=None)),  # D1 posing as D0
           (keys.obs("D3"), b"\xc1 not msgpack")]
    for key, msg in good + bad:  # a route's tag is its kind, the key's third part
        feed.inbox.put(watch.Item(key.split("/")[2], key, msg if isinstance(msg, bytes) else wire.encode(msg), False))
    feed.drain()
    snap = m.snapshot()
    assert snap["nodes"]["D1"]["v"] == -2.5 and snap["nodes"]["D3"]["a"] == [0, 1] and snap["run"]["tick"] == 1
    bads = {e["who"]: e["text"] for e in snap["events"] if e["kind"] == "bad"}
    assert bads["node/D0"] == "dropped 2 bad messages in all (spoof 2)"
    assert "spoof" in bads["nb/D0"] and "garbage" in bads["obs/D3"], bads


def test_the_watchers_zenoh_config_downsamples_each_nodes_keys(tmp_path):
    """The per-tick keys of each node and group are sampled on the way in; a JSON --zenoh-config keeps its own
    settings beside the rules, and one that is not JSON (JSON5 with comments) is left as it is."""
    keys = watch.wire.Keys(RUN)
    tc = watch.sampled(watch.TransportConfig(), keys, ["D0", "D1"], ["D2-D3"])
    try:
        doc = json.loads(Path(tc.config_file).read_text())
    finally:
        os.unlink(tc.config_file)
    rules = doc["downsampling"][0]["rules"]
    assert doc["downsampling"][0]["flows"] == ["ingress"] and {r["freq"] for r in rules} == {watch.SAMPLE_HZ}
    per_node = {f"dvf/{RUN}/{k}/{n}" for k in ("obs", "nb", "req") for n in ("D0", "D1")}
    assert {r["key_expr"] for r in rules} == per_node | {f"dvf/{RUN}/obss/D2-D3", f"dvf/{RUN}/reqs/D2-D3"}
    own = tmp_path / "own.json5"
    own.write_text(json.dumps({"mode": "client", "transport": {"auth": {"usrpwd": {"user": "w"}}}}))
    tc = watch.sampled(watch.TransportConfig(config_file=str(own)), keys, ["D0"], [])
    try:
        doc = json.loads(Path(tc.config_file).read_text())
    finally:
        os.unlink(tc.config_file)
    assert doc["transport"]["auth"]["usrpwd"]["user"] == "w" and len(doc["downsampling"][0]["rules"]) == 3
    own.write_text("// a comment\n{ mode: 'client' }\n")
    assert watch.sampled(watch.TransportConfig(config_file=str(own)), keys, ["D0"], []).config_file == str(own)


def test_a_page_that_falls_behind_gets_a_snapshot_instead_of_a_queue():
    """Deltas for a page that does not read are never waited for: past QUEUE_MAX its queue is dropped and the
    page is marked for a fresh snapshot."""
    server = pytest.importorskip("dvf.web.server")

    async def go():
        page = server.Page()
        for k in range(server.QUEUE_MAX + 5):
            page.offer(b"data: %d\n\n" % k)
        return page.resync, page.queue.qsize()

    resync, queued = asyncio.run(go())
    assert resync and queued < server.QUEUE_MAX


# ---- the server's process: SIGTERM, a page that goes away --------------------------------------------


def fake_finished_run(out: Path, ticks: int = 400) -> None:
    """A finished run's directory as a compose volume holds it (no pids.json): events.jsonl and summary.json."""
    out.mkdir(parents=True, exist_ok=True)
    events = [{"time": 1.0, "event": "run", "run": RUN, "grid": "B", "algorithm": "dvf", "learn_steps": ticks - 100,
               "eval_steps": 100}]
    events += [{"time": 2.0, "event": "cost", "tick": t, "cost": 50.0 / (1 + t)} for t in range(ticks)]
    (out / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    (out / "summary.json").write_text(json.dumps({"ticks_per_second": 400.0, "runs": [
        {"eval_avg_cost": float(np.mean([50.0 / (1 + t) for t in range(ticks - 100, ticks)])),
         "learn_avg_cost": 1.0, "cost_series_sha256": "cd" * 32}]}))


def start_web(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, str]:
    """`dvf watch ARGS --web --port 0`, its output in a file; (the process, the page's URL)."""
    log = tmp_path / f"web-{time.monotonic_ns()}.log"
    with log.open("wb") as f:
        p = subprocess.Popen([*DVF, "watch", *args, "--web", "--port", "0"], cwd=ROOT, stdout=f,
                             stderr=subprocess.STDOUT, start_new_session=True)
    url = []

    def printed() -> bool:
        for line in log.read_text().splitlines():
            if " at http://" in line:
                url.append(line.split(" at ", 1)[1].split()[0])
                return True
        return p.poll() is not None

    try:
        assert wait_until(printed, 60) and url, f"dvf watch --web printed no URL: {log.read_text()[-2000:]}"
    except BaseException:
        stop_group(p)
        raise
    p.log = log  # type: ignore[attr-defined]
    return p, url[0]


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def stop_web(p: subprocess.Popen) -> int:
    """SIGTERM, as systemd or docker stop sends it: the server's exit code (it must end by itself, cleanly)."""
    p.send_signal(signal.SIGTERM)
    try:
        return p.wait(timeout=30)
    finally:
        stop_group(p)


def test_the_server_drops_a_page_that_goes_away_and_ends_cleanly_on_sigterm(tmp_path):
    """A page's event stream counts while it is open and is gone soon after its socket closes; SIGTERM ends the
    server with exit code 0 and nothing on stderr, however many pages are open."""
    pytest.importorskip("aiohttp")
    fake_finished_run(tmp_path / "run")
    p, url = start_web(tmp_path, str(tmp_path / "run"))
    try:
        assert get_json(url + "health") == {"pages": 0, "status": "replay"}
        host, port = url.split("//")[1].strip("/").split(":")
        socks = []
        for _ in range(2):
            s = socket.create_connection((host, int(port)), timeout=5)
            s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
            assert b"200 OK" in s.recv(65536)
            socks.append(s)
        assert wait_until(lambda: get_json(url + "health")["pages"] == 2, 10)
        socks.pop().close()
        assert wait_until(lambda: get_json(url + "health")["pages"] == 1, 15), "a closed page was not dropped"
        snap = get_json(url + "state")
        assert snap["run"]["status"] == "replay" and snap["run"]["final"]["eval_avg_cost"] > 0
        assert stop_web(p) == 0, p.log.read_text()
        assert "Traceback" not in p.log.read_text()
        socks[0].close()
    finally:
        stop_group(p)


def test_web_mode_without_the_extra_or_with_a_taken_port_is_one_line(tmp_path):
    """Without the web extra, or on a port already taken: exit 2, one line naming the fix."""
    fake_finished_run(tmp_path / "run")
    no_aiohttp = ("import sys; sys.modules['aiohttp'] = None; from dvf.cli.main import main; "
                  "sys.argv = ['dvf', *sys.argv[1:]]; sys.exit(main())")
    r = subprocess.run([DVF[0], "-c", no_aiohttp, "watch", str(tmp_path / "run"), "--web"], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "dvf watch: error: dvf watch --web needs the web extra (aiohttp is missing): pip install 'dvf[web]'"], r.stderr
    pytest.importorskip("aiohttp")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = subprocess.run([*DVF, "watch", str(tmp_path / "run"), "--web", "--port", str(port)], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"--port {port}: cannot listen" in r.stderr and "another --port" in r.stderr


def test_watch_help_shows_the_web_mode_with_an_example():
    """`dvf watch --help` names --web and --port and gives a --web example."""
    r = subprocess.run([*DVF, "watch", "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0 and "--web" in r.stdout and "--port" in r.stdout
    assert "  dvf watch runs/up --web --port 8765\n" in r.stdout


# ---- a headless Chromium over the DevTools protocol ----------------------------------------------------


class Chromium:
    """A headless Chromium with one page, driven over the DevTools protocol; stop() ends its process group."""

    def __init__(self, tmp_path: Path) -> None:
        self.profile = tmp_path / f"chromium-{time.monotonic_ns()}"
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
             "--no-first-run", "--remote-debugging-port=0", f"--user-data-dir={self.profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.ws = self.session = None
        self.errors: list[str] = []
        self.requests: list[str] = []  # every URL the page asked for
        self._next, self._waiting = 0, {}

    async def open(self, url: str, width: int = 1400, height: int = 900) -> None:
        """A new page of that size at `url`."""
        import aiohttp

        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().strip()):
            assert time.monotonic() < deadline and self.proc.poll() is None, "chromium did not start"
            await asyncio.sleep(0.05)
        port = port_file.read_text().split()[0]
        self.session = aiohttp.ClientSession()
        async with self.session.put(f"http://127.0.0.1:{port}/json/new?about:blank") as r:
            target = await r.json()
        self.ws = await self.session.ws_connect(target["webSocketDebuggerUrl"], max_msg_size=0)
        self._reader = asyncio.create_task(self._read())
        await self.call("Runtime.enable")
        await self.call("Network.enable")
        await self.call("Page.enable")
        await self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                        mobile=False)
        await self.call("Page.navigate", url=url)

    async def _read(self) -> None:
        async for msg in self.ws:
            m = json.loads(msg.data)
            if "id" in m and m["id"] in self._waiting:
                self._waiting.pop(m["id"]).set_result(m)
            elif m.get("method") == "Runtime.exceptionThrown":
                self.errors.append(json.dumps(m["params"]["exceptionDetails"])[:500])
            elif m.get("method") == "Network.requestWillBeSent":
                self.requests.append(m["params"]["request"]["url"])

    async def call(self, method: str, **params) -> dict:
        """One DevTools command; its result."""
        self._next += 1
        fut = self._waiting[self._next] = asyncio.get_running_loop().create_future()
        await self.ws.send_json({"id": self._next, "method": method, "params": params})
        m = await asyncio.wait_for(fut, 30)
        assert "error" not in m, m
        return m["result"]

    async def js(self, expr: str):
        """The value of a JavaScript expression in the page."""
        r = await self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        assert "exceptionDetails" not in r, r
        return r["result"].get("value")

    async def wait_for(self, expr: str, timeout: float, what: str = ""):
        """Poll `expr` until it is truthy; its value (the test fails after `timeout` seconds)."""
        deadline = time.monotonic() + timeout
        while True:
            v = await self.js(expr)
            if v:
                return v
            assert time.monotonic() < deadline, f"{what or expr} not within {timeout} s"
            await asyncio.sleep(0.1)

    async def hover(self, selector: str) -> None:
        """Move the mouse to the middle of an element."""
        box = await self.js(f"(() => {{ const r = document.querySelector({selector!r}).getBoundingClientRect();"
                            f" return [r.x + r.width / 2, r.y + r.height / 2]; }})()")
        await self.call("Input.dispatchMouseEvent", type="mouseMoved", x=box[0], y=box[1])

    async def screenshot(self, path: Path) -> Path:
        """A PNG of the page; also copied into $DVF_WEB_SCREENSHOTS if that is set."""
        shot = await self.call("Page.captureScreenshot", format="png")
        path.write_bytes(base64.b64decode(shot["data"]))
        if os.environ.get("DVF_WEB_SCREENSHOTS"):
            shutil.copy(path, Path(os.environ["DVF_WEB_SCREENSHOTS"]) / path.name)
        return path

    async def close(self) -> None:
        """Close the DevTools connection (the browser runs on until stop())."""
        if self.ws is not None:
            await self.ws.close()
        if self.session is not None:
            await self.session.close()

    def stop(self) -> None:
        """End the browser and every process it started."""
        stop_group(self.proc, signal.SIGKILL, timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)


async def in_browser(tmp_path: Path, url: str, scenario, width: int = 1400, height: int = 900) -> None:
    """Run `await scenario(browser)` on a page at `url`; the browser always ends, the page threw nothing and
    fetched nothing but from dvf's server."""
    browser = Chromium(tmp_path)
    try:
        await browser.open(url, width, height)
        await browser.wait_for("document.querySelectorAll('#nodes .node').length > 0", 30, "the drawing")
        await scenario(browser)
        assert not browser.errors, browser.errors
        assert browser.requests and all(u.startswith(url) for u in browser.requests), browser.requests
    finally:
        await browser.close()
        browser.stop()


# Every visible text of the drawing and the chart: [text, its box clipped to its SVG's (a zoomed drawing hides
# what falls outside), the box of its node's symbol or null].
TEXTS = """(() => [...document.querySelectorAll('#grid text, #chart text')]
  .filter(t => t.textContent.trim() && getComputedStyle(t).display !== 'none')
  .map(t => { const r = t.getBoundingClientRect(), c = t.ownerSVGElement.getBoundingClientRect(),
                own = t.id.startsWith('label-') ? document.getElementById('node-' + t.id.slice(6)) : null,
                o = own && own.getBoundingClientRect();
              const box = [Math.max(r.left, c.left), Math.max(r.top, c.top), Math.min(r.right, c.right),
                           Math.min(r.bottom, c.bottom)];
              return [t.textContent, box, o && [o.left, o.top, o.right, o.bottom], r.left >= c.left &&
                      r.right <= c.right && r.top >= c.top && r.bottom <= c.bottom]; })
  .filter(([, b]) => b[2] > b[0] && b[3] > b[1]))()"""


def assert_no_text_overlaps(texts: list) -> None:
    """No two visible texts overlap, and a node's label stays within its own symbol."""
    for i, (a, ra, own, whole) in enumerate(texts):
        if own is not None and whole:
            assert ra[0] >= own[0] - 1 and ra[2] <= own[2] + 1 and ra[1] >= own[1] - 1 and ra[3] <= own[3] + 1, a
        for b, rb, _, _ in texts[i + 1:]:
            assert min(ra[2], rb[2]) - max(ra[0], rb[0]) <= 0.5 or min(ra[3], rb[3]) - max(ra[1], rb[1]) <= 0.5, (a, b)


STATUS = ("(() => Object.fromEntries([...document.querySelectorAll('#nodes .node.D')]"
          ".map(e => [e.dataset.id, e.dataset.status])))()")
TICK = "parseInt((document.getElementById('tick') || {textContent: ''}).textContent.replace(/,/g, ''))"


@needs_browser
@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_a_live_run_of_b_in_the_browser(tmp_path):
    """On a live dvf up of grid B the page shows every distributor up and the tick advancing; hovering over D1
    shows its V_i, action, reward and table size; no text overlaps; D1 killed is away within 2 s and up again
    once restarted from pids.json; a closed browser leaves no stream behind; SIGTERM ends the server cleanly."""
    pytest.importorskip("aiohttp")
    out = tmp_path / "up"
    up = start_up(out, "--grid", "B", "--learn-steps", "60000", "--eval-steps", "1000")
    web = restarted = None
    try:
        assert started(out, 90), "the run did not tick"
        web, url = start_web(tmp_path, str(out))

        async def scenario(b: Chromium) -> None:
            nonlocal restarted
            await b.wait_for(f"Object.values({STATUS}).join() === 'up,up,up,up'", 30, "every distributor up")
            assert sorted(await b.js(STATUS)) == ["D0", "D1", "D2", "D3"]
            first = await b.wait_for(TICK, 30, "a tick")
            await b.wait_for(f"{TICK} > {first}", 15, "the tick advancing")
            await b.wait_for("document.querySelectorAll('#lines .line:not(.unknown)').length === 8", 15, "line levels")
            await b.hover("#node-D1")
            tip = await b.wait_for("!document.getElementById('tip').hidden && document.getElementById('tip').innerText",
                                   10, "the tooltip")
            for part in ("D1: distributor, up", "V_i = ", "reward R_i = ", "action: line 2 ", "Q table 3,888 states"):
                assert part in tip, tip
            assert_no_text_overlaps(await b.js(TEXTS))
            if os.environ.get("DVF_WEB_SCREENSHOTS"):  # for the docs: a chart with some learning in it
                await b.wait_for(f"{TICK} > 20000", 240, "tick 20000")
                await b.hover("#node-D1")
            await b.screenshot(tmp_path / "live-view-B.png")

            row = pid_of(out, "D1")
            os.kill(row["pid"], signal.SIGKILL)
            killed = time.monotonic()
            await b.wait_for(f"{STATUS}.D1 === 'away'", 2.0, "D1 away within 2 s of its kill")
            assert time.monotonic() - killed < 2.0
            assert (await b.js(STATUS))["D0"] != "away"
            restarted = subprocess.Popen(row["argv"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         start_new_session=True)
            await b.wait_for(f"{STATUS}.D1 === 'up'", 90, "D1 up again after its restart")
            listed = await b.js("[...document.querySelectorAll('#events li')].map(li => li.innerText)")
            about = [e.split() for e in listed if "node/D1" in e]
            assert ["leave", "node/D1"] in [e[2:4] for e in about] and [e[2:4] for e in about].count(
                ["join", "node/D1"]) == 2, listed

        asyncio.run(in_browser(tmp_path, url, scenario))
        assert wait_until(lambda: get_json(url + "health")["pages"] == 0, 15), "the closed page's stream is still open"
        assert stop_web(web) == 0, web.log.read_text()
        assert "Traceback" not in web.log.read_text()
    finally:
        if web is not None:
            stop_group(web, signal.SIGTERM)
        if restarted is not None:
            stop_group(restarted, signal.SIGTERM)
        stop_group(up, signal.SIGINT)


@needs_browser
@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_a_finished_run_replays_to_its_final_cost(tmp_path):
    """A run that has ended is replayed from its files: its final figures are summary.json's, the slider played to
    the end reaches the last tick with the evaluation average of the run, and mid-way it shows an earlier tick."""
    pytest.importorskip("aiohttp")
    out = tmp_path / "done"
    r = dvf_up(out, "--grid", "B", "--learn-steps", "2000", "--eval-steps", "500")
    assert r.returncode == 0, r.stdout + r.stderr
    final = read_summary(out)["runs"][0]["eval_avg_cost"]
    web, url = start_web(tmp_path, str(out))
    try:
        async def scenario(b: Chromium) -> None:
            shown = float(await b.wait_for("document.getElementById('final-eval') && "
                                           "document.getElementById('final-eval').textContent", 15, "final figures"))
            assert shown == pytest.approx(final, rel=1e-5)
            await b.js("(() => { const s = document.getElementById('slider'); s.value = String(Math.floor(s.max / 2));"
                       " s.dispatchEvent(new Event('input')); })()")
            mid = await b.wait_for(f"{TICK} < 2499 && {TICK}", 5, "the slider's tick")
            assert 0 < mid < 2499 and await b.js("document.getElementById('phase').textContent") == "learn"
            await b.js("document.getElementById('play').click()")
            await b.wait_for(f"{TICK} === 2499", 60, "the replay reaching the last tick")
            avg = float(await b.js("document.getElementById('phase-avg').textContent"))
            assert avg == pytest.approx(final, rel=1e-3)
            assert_no_text_overlaps(await b.js(TEXTS))

        asyncio.run(in_browser(tmp_path, url, scenario))
        assert stop_web(web) == 0, web.log.read_text()
    finally:
        stop_group(web, signal.SIGTERM)


@needs_browser
@pytest.mark.timeout(300)
def test_a_128_distributor_grid_is_drawn_without_overlapping_text(tmp_path):
    """The largest grid the page is for: a finished run of a generated 128-distributor feeder (files only, no
    processes) shows all 128 distributors, labels only on hover, no text overlapping; zoomed in, the labels fit
    their symbols again."""
    pytest.importorskip("aiohttp")
    grid = tmp_path / "tree128.toml"
    g = subprocess.run([*DVF, "gen", "--family", "tree", "--distributors", "128", "--branching", "3", "--out",
                        str(grid)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert g.returncode == 0, g.stderr
    fake_finished_run(tmp_path / "run")
    web, url = start_web(tmp_path, str(tmp_path / "run"), "--grid", str(grid))
    try:
        async def scenario(b: Chromium) -> None:
            assert len(await b.js(STATUS)) == 128
            texts = await b.js(TEXTS)
            assert not [t for t in texts if t[2] is not None], "labels drawn where they do not fit"
            assert_no_text_overlaps(texts)
            for _ in range(12):  # zoom in on the middle of the drawing
                await b.call("Input.dispatchMouseEvent", type="mouseWheel", x=400, y=300, deltaX=0, deltaY=-100)
            await b.wait_for("[...document.querySelectorAll('#labels text')].some(t => t.style.display !== 'none')",
                             10, "labels once zoomed in")
            assert_no_text_overlaps(await b.js(TEXTS))

        asyncio.run(in_browser(tmp_path, url, scenario))
        assert stop_web(web) == 0, web.log.read_text()
    finally:
        stop_group(web, signal.SIGTERM)


@needs_browser
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_64_distributor_feeder_stays_readable(tmp_path):
    """A live run of the 64-distributor feeder: every distributor drawn and up, no label drawn where it would not
    fit (they show on hover), no text overlapping; hovering a node shows its values."""
    pytest.importorskip("aiohttp")
    grid = tmp_path / "tree64.toml"
    g = subprocess.run([*DVF, "gen", "--family", "tree", "--distributors", "64", "--branching", "3", "--out",
                        str(grid)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert g.returncode == 0, g.stderr
    out = tmp_path / "up"
    up = start_up(out, "--grid", str(grid), "--learn-steps", "20000", "--eval-steps", "1000")
    web = None
    try:
        assert started(out, 400), "the run did not tick"
        web, url = start_web(tmp_path, str(out))

        async def scenario(b: Chromium) -> None:
            await b.wait_for(f"Object.values({STATUS}).length === 64 && "
                             f"Object.values({STATUS}).every(s => s === 'up')", 120, "64 distributors up")
            await b.wait_for(f"{TICK} > 0", 30, "a tick")
            await b.wait_for("document.querySelectorAll('#lines .line:not(.unknown)').length > 100", 30, "line levels")
            texts = await b.js(TEXTS)
            assert not [t for t in texts if t[2] is not None], "labels drawn on a grid too dense for them"
            assert_no_text_overlaps(texts)
            await b.hover("#node-D40")
            tip = await b.wait_for("!document.getElementById('tip').hidden && document.getElementById('tip').innerText",
                                   10, "the tooltip")
            assert "D40: distributor" in tip and "V_i = " in tip, tip
            if os.environ.get("DVF_WEB_SCREENSHOTS"):  # for the docs: a chart with some learning in it
                await b.wait_for(f"{TICK} > 3000", 600, "tick 3000")
                await b.hover("#node-D40")
            await b.screenshot(tmp_path / "live-view-tree64.png")

        asyncio.run(in_browser(tmp_path, url, scenario, 1400, 900))
        assert stop_web(web) == 0, web.log.read_text()
    finally:
        if web is not None:
            stop_group(web, signal.SIGTERM)
        stop_group(up, signal.SIGINT)
