"""`dvf watch --web`'s HTTP server (aiohttp): the page and its files, and the model as server-sent events.

A page gets one snapshot and then the deltas of each flush (FLUSH_S apart, whatever the run's tick rate). Each
page has a bounded queue of its own: one that reads slowly, or not at all, misses deltas and gets a fresh
snapshot when it reads again; nothing waits for it, neither the other pages nor the run.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

from aiohttp import web

from dvf.web.state import Model

STATIC = Path(__file__).with_name("static")
FLUSH_S = 0.25  # s between two deltas: four a second at most, however fast the run ticks
PING_S = 2.0  # s of silence after which a page gets a comment line, so a page that went away is noticed
QUEUE_MAX = 16  # deltas queued for a page that reads slowly; past that it gets a snapshot instead
WRITE_TIMEOUT_S = 20.0  # s one write to a page may take before that page is dropped
TASKS_STOP_S = 15.0  # s the tasks beside the server get to finish once it stops (a zenoh close takes up to 5)
CLOSE = b""  # queued to end a page's stream

Task = Callable[[asyncio.Event], Awaitable[None]]


def dumps(msg: dict) -> bytes:
    """A message as compact JSON (the model sends no NaN: a page's JSON.parse would refuse it)."""
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def encode(msg: dict) -> bytes:
    """One server-sent event of a message."""
    return b"data: " + dumps(msg) + b"\n\n"


class Page:
    """One page's stream: deltas queued for it, or a mark that it fell behind and needs a snapshot."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[bytes] = asyncio.Queue(QUEUE_MAX)
        self.resync = False

    def offer(self, data: bytes) -> None:
        """Queue a delta without waiting; a page whose queue is full is resynchronised instead."""
        try:
            self.queue.put_nowait(data)
        except asyncio.QueueFull:
            self.clear()
            self.resync = True

    def clear(self) -> None:
        """Drop what is queued."""
        while not self.queue.empty():
            self.queue.get_nowait()

    def close(self) -> None:
        """End the stream (the server stops)."""
        self.clear()
        self.queue.put_nowait(CLOSE)


class Server:
    """The page's routes over one Model."""

    def __init__(self, model: Model, before_flush: Callable[[], None] | None = None) -> None:
        self.model = model
        self.before_flush = before_flush  # called before each flush: feed what came in to the model
        self.pages: set[Page] = set()
        self.stopping = False

    def app(self) -> web.Application:
        """The aiohttp application."""
        app = web.Application()
        app.router.add_get("/", self.index)
        app.router.add_get("/events", self.events)
        app.router.add_get("/state", self.state)
        app.router.add_get("/health", self.health)
        app.router.add_static("/static", STATIC, follow_symlinks=False)
        return app

    async def index(self, request: web.Request) -> web.FileResponse:
        """The page."""
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def state(self, request: web.Request) -> web.Response:
        """The model's snapshot as one JSON document (for scripts)."""
        return web.Response(body=dumps(self.model.snapshot()), content_type="application/json")

    async def health(self, request: web.Request) -> web.Response:
        """How many pages are connected, and the run's status."""
        return web.json_response({"pages": len(self.pages), "status": self.model.status})

    async def events(self, request: web.Request) -> web.StreamResponse:
        """The event stream of one page: a snapshot, then deltas (a snapshot again after it fell behind)."""
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        page = Page()
        self.pages.add(page)
        try:
            await self._write(resp, encode(self.model.snapshot()))
            while not self.stopping:
                if page.resync:
                    page.resync = False
                    await self._write(resp, encode(self.model.snapshot()))
                try:
                    data = await asyncio.wait_for(page.queue.get(), PING_S)
                except TimeoutError:
                    data = b": ping\n\n"
                if data == CLOSE:
                    break
                await self._write(resp, data)
        except (ConnectionError, TimeoutError):
            pass  # the page went away, or stopped reading: its stream ends, nothing else waited for it
        finally:
            self.pages.discard(page)
        return resp

    @staticmethod
    async def _write(resp: web.StreamResponse, data: bytes) -> None:
        await asyncio.wait_for(resp.write(data), WRITE_TIMEOUT_S)

    async def flush_loop(self, stop: asyncio.Event) -> None:
        """Every FLUSH_S: feed the model, and offer its delta to every page."""
        while not stop.is_set():
            if self.before_flush is not None:
                self.before_flush()
            msg = self.model.delta()
            if msg is not None:
                data = encode(msg)
                for page in list(self.pages):
                    page.offer(data)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), FLUSH_S)

    def close_pages(self) -> None:
        """End every page's stream."""
        self.stopping = True
        for page in list(self.pages):
            page.close()


def listen(port: int, host: str = "127.0.0.1") -> socket.socket:
    """A listening TCP socket on host:port (port 0: a free one); OSError if it is taken."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(64)
    except OSError:
        sock.close()
        raise
    return sock


def serve(server: Server, sock: socket.socket, tasks: tuple[Task, ...] = (), seconds: float | None = None,
          on_start: Callable[[str], None] | None = None) -> None:
    """Serve on `sock` until SIGTERM or SIGINT (or `seconds`), with `tasks` beside; then close everything."""
    asyncio.run(_serve(server, sock, tasks, seconds, on_start))


async def _serve(server: Server, sock: socket.socket, tasks: tuple[Task, ...], seconds: float | None,
                 on_start: Callable[[str], None] | None) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    runner = web.AppRunner(server.app(), handle_signals=False, shutdown_timeout=2.0, access_log=None)
    await runner.setup()
    await web.SockSite(runner, sock).start()
    host, port = sock.getsockname()[:2]
    if on_start is not None:
        on_start(f"http://{host}:{port}/")
    running = [asyncio.create_task(server.flush_loop(stop))] + [asyncio.create_task(t(stop)) for t in tasks]
    for t in running:  # a task that fails (the run cannot be joined) stops the server, and its error is raised
        t.add_done_callback(lambda t: stop.set() if t.cancelled() or t.exception() is not None else None)
    end = None if seconds is None else time.monotonic() + seconds
    try:
        while not stop.is_set():
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), left)
    finally:
        stop.set()
        server.close_pages()
        done, pending = await asyncio.wait(running, timeout=TASKS_STOP_S)
        for t in pending:
            t.cancel()
        await runner.cleanup()
        for t in done:
            if not t.cancelled() and t.exception() is not None:
                raise t.exception()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
