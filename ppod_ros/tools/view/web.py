"""The web side of ``ppod view``: an aiohttp server in its own thread, one page and one WebSocket.

``GET /`` is the page, ``/static/...`` its assets (all in the package: the page works offline),
``/ws`` the WebSocket. Per open page the server sends, from :class:`ViewModel` snapshots:

* a JSON ``state`` message every ``state_period`` s (badges, schedule, new curve points since the
  page's cursor, tiles' metadata, tele-op and capture state, the node and topic panel);
* each slot's newest camera frame as a binary message, at most once per new frame and every
  ``frame_period`` s: a 15-byte header ``<B H I i I`` (kind 1, slot, frame seq, episode uid, t),
  then the JPEG. A slow page simply gets fewer frames: each send is awaited before the next.

Requests from elsewhere than this server's own pages are refused (:func:`refusal`: the ``Host``
and ``Origin`` checks). The page sends JSON commands (:meth:`ViewModel.command`). A closed tab
releases its tele-op slots (one stop on ``cmd_vel``); malformed, oversized or unknown input is
answered with an error (at most ``MAX_ANSWERS`` waiting per page, the rest dropped) and never
reaches ROS.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import struct
import threading
import time
from pathlib import Path

from aiohttp import WSCloseCode, WSMsgType, web

from ppod_ros.tools.view.model import ViewModel

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
FRAME_HEADER = struct.Struct("<BHIiI")  # kind, slot, seq, episode uid, t
FRAME_KIND = 1
MAX_MESSAGE = 16 * 1024  # bytes of one command from the page
MAX_ANSWERS = 16  # error/ok answers waiting per page; more are dropped (a flood of bad input)


LOOPBACK_NAMES = {"127.0.0.1", "localhost", "::1"}


def refusal(bound_host: str, host_header: str | None, origin: str | None) -> str | None:
    """Why a request is refused (403), or None. The robot is driven through this server, so a page
    of another site open in the same browser must not reach it:

    * bound to the loopback (the default), the ``Host`` header must name the loopback: a page
      whose own name was re-bound to 127.0.0.1 (DNS rebinding) sends its own name;
    * a WebSocket opened by a browser carries ``Origin``: it must be this server's own origin
      (scheme-less ``host:port`` equal to ``Host``), as pages served from here have. Clients that
      are not browsers send no ``Origin`` and are let in, as on any local port.
    """
    from urllib.parse import urlsplit

    def name(netloc: str) -> str:
        try:
            return (urlsplit("//" + netloc).hostname or "").lower()
        except ValueError:
            return ""

    if bound_host.lower().strip("[]") in LOOPBACK_NAMES and name(host_header or "") not in LOOPBACK_NAMES:
        return f"Host {str(host_header)[:80]!r} is not this machine's loopback: refused (ppod view serves 127.0.0.1)"
    if origin is not None:
        try:
            netloc = urlsplit(origin).netloc.lower()
        except ValueError:
            netloc = ""
        if not netloc or netloc != (host_header or "").lower():
            return f"Origin {origin[:80]!r} is not this page's: refused (another site cannot drive the robot)"
    return None


class WebServer:
    """Serves the page for ``model`` on ``host:port`` (0: a free port; :attr:`port` is the one bound)."""

    def __init__(
        self,
        model: ViewModel,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        state_period: float = 0.5,
        frame_period: float = 1.0 / 15.0,
    ):
        self.model, self.host, self.port = model, host, int(port)
        self.state_period, self.frame_period = float(state_period), float(frame_period)
        self._sockets: set[web.WebSocketResponse] = set()  # the open pages, closed first at a stop
        self.frames_sent = 0
        self.refused = 0  # requests refused by :func:`refusal`
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> None:
        """Bind and serve in a daemon thread; raises what binding raised (e.g. the port is taken)."""
        self._thread = threading.Thread(target=self._run, name="ppod-view-web", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            raise RuntimeError("the web server did not start")
        if self._error is not None:
            raise self._error

    def stop(self, timeout: float = 5.0) -> None:
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass  # the loop is already closed (binding failed)
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as exc:  # noqa: BLE001 - handed to start()'s caller
            self._error = exc
            self._started.set()
        finally:
            self._loop.close()

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        app = web.Application(client_max_size=MAX_MESSAGE, middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_static("/static/", STATIC_DIR, follow_symlinks=False)
        # shutdown_timeout: how long a stop waits for handlers still running (aiohttp's default: 60 s)
        runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, self.host, self.port)
        await site.start()
        self.port = int(runner.addresses[0][1])  # the port bound (``port`` 0: a free one)
        self._started.set()
        try:
            await self._stop.wait()
        finally:
            # An open page's handler waits for its next message: close the sockets first, or the
            # stop waits for every page (a stopped view then hung until aiohttp's shutdown timeout)
            for ws in list(self._sockets):
                await ws.close(code=WSCloseCode.GOING_AWAY, message=b"ppod view stopped")
            await runner.cleanup()

    # -- handlers -----------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler):
        why = refusal(self.host, request.headers.get("Host"), request.headers.get("Origin"))
        if why is not None:
            self.refused += 1
            return web.Response(status=403, text=why + "\n")
        return await handler(request)

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_MESSAGE)
        await ws.prepare(request)
        self._sockets.add(ws)
        client = next(self._ids)
        answers: asyncio.Queue = asyncio.Queue(maxsize=MAX_ANSWERS)
        sender = asyncio.create_task(self._send_loop(ws, client, answers))
        starting: set[asyncio.Task] = set()  # a capture's start, built in a worker thread

        def answer_later(task: asyncio.Task) -> None:
            starting.discard(task)
            if task.cancelled():
                return
            exc = task.exception()
            answer = {"type": "error", "text": f"capture start failed: {exc!r}"} if exc is not None else task.result()
            if exc is not None:
                log.error("capture start failed", exc_info=exc)
            if not answers.full():
                answers.put_nowait(answer)

        try:
            async for m in ws:
                if m.type == WSMsgType.TEXT:
                    try:
                        cmd = json.loads(m.data)
                    except (ValueError, RecursionError):  # RecursionError: '[' nested 16,000 deep
                        cmd = None
                    if isinstance(cmd, dict) and cmd.get("type") == "capture" and cmd.get("action") == "start":
                        # reserved here, in order with this page's other commands (a Stop after it
                        # cancels it); built in a thread (its rclpy context: about a second), not on
                        # the loop that serves every page, and not waited for here, so that this
                        # page's keys and heartbeats keep being read (a silent page stops its robot)
                        answer = self.model.begin_capture(client, cmd, time.monotonic())
                        if answer is None:
                            task = asyncio.ensure_future(
                                asyncio.to_thread(self.model.finish_capture, client, time.monotonic())
                            )
                            starting.add(task)
                            task.add_done_callback(answer_later)
                            continue
                    else:
                        answer = self.model.command(client, cmd, time.monotonic())
                elif m.type == WSMsgType.BINARY:
                    answer = {"type": "error", "text": "commands are JSON text"}
                else:
                    continue
                if answer is not None and not answers.full():
                    answers.put_nowait(answer)
                await asyncio.sleep(0)  # a flood of commands still lets the sender run
        finally:
            sender.cancel()
            self._sockets.discard(ws)
            self.model.command(client, {"type": "release"}, time.monotonic())
        return ws

    async def _send_loop(self, ws: web.WebSocketResponse, client: int, answers: asyncio.Queue) -> None:
        model = self.model
        cursor, sent_seq, next_state = -1, {}, 0.0
        try:
            await ws.send_str(json.dumps({"type": "hello", "client": client, "info": model.info}))
            while not ws.closed:
                now = time.monotonic()
                if now >= next_state:
                    next_state = now + self.state_period
                    msg, cursor = model.snapshot(now, cursor)
                    await ws.send_str(json.dumps(msg))
                frames = []
                with model.lock:
                    for slot, tile in model.tiles.tiles.items():
                        if tile.kind == "image" and tile.seq != sent_seq.get(slot):
                            f = model.tiles.jpeg(slot)
                            if f is not None:
                                frames.append((slot, f))
                for slot, (seq, uid, t, jpeg) in frames:
                    await ws.send_bytes(FRAME_HEADER.pack(FRAME_KIND, slot, seq, uid, max(t, 0)) + jpeg)
                    sent_seq[slot] = seq
                    self.frames_sent += 1
                while not answers.empty():
                    await ws.send_str(json.dumps(answers.get_nowait()))
                await asyncio.sleep(self.frame_period)
        except (ConnectionResetError, RuntimeError, asyncio.CancelledError):
            return  # the page went away
