"""``ppod view``'s web server on a model without ROS: the page and its assets, the WebSocket's state
and frame messages, and bad use (garbage, binary, a flood of keys, a closed page) answered without
harm. In process, on 127.0.0.1 and a free port."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp", reason="ppod view needs the view extra: pip install -e '.[view]'")

from ppod_ros.tools.view.model import ViewModel  # noqa: E402
from ppod_ros.tools.view.web import FRAME_HEADER, WebServer  # noqa: E402


@pytest.fixture
def served():
    model = ViewModel(info={"slot_prefix": "env"})
    model.teleop.drivable = {0}
    server = WebServer(model, "127.0.0.1", 0, state_period=0.05, frame_period=0.02)
    server.start()
    try:
        yield model, server
    finally:
        server.stop()


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


def test_page_and_assets_are_served(served):
    _, server = served
    base = f"http://127.0.0.1:{server.port}"

    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.get(base + "/") as r:
                assert r.status == 200 and "ppod view" in await r.text()
            for path in ("/static/view.js", "/static/view.css", "/static/vendor/uPlot.iife.js"):
                async with s.get(base + path) as r:
                    assert r.status == 200, path
            async with s.get(base + "/static/../web.py") as r:
                assert r.status in (403, 404)

    _run(go())


def test_websocket_sends_state_and_each_new_frame_once(served):
    model, server = served
    img = np.full((4, 4, 3), 90, np.uint8).tobytes()

    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.ws_connect(f"http://127.0.0.1:{server.port}/ws") as ws:
                hello = json.loads((await ws.receive()).data)
                assert hello["type"] == "hello" and hello["info"]["slot_prefix"] == "env"
                with model.lock:
                    model.tiles.on_image(3, 99, 12, 4, 4, "rgb8", img, time.monotonic())
                frames, states = [], []
                deadline = time.monotonic() + 5
                while time.monotonic() < deadline and (not frames or len(states) < 3):
                    m = await ws.receive(timeout=5)
                    if m.type == aiohttp.WSMsgType.BINARY:
                        frames.append(m.data)
                    else:
                        states.append(json.loads(m.data))
                assert len(frames) == 1, "a frame is sent once, not on every tick"
                kind, slot, seq, uid, t = FRAME_HEADER.unpack_from(frames[0])
                assert (kind, slot, seq, uid, t) == (1, 3, 1, 99, 12)
                assert frames[0][FRAME_HEADER.size : FRAME_HEADER.size + 2] == b"\xff\xd8"
                st = [m for m in states if m["type"] == "state"][-1]
                assert st["tiles"]["3"]["episode"] == 99

    _run(go())


def test_bad_use_is_answered_and_harmless(served):
    model, server = served

    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.ws_connect(f"http://127.0.0.1:{server.port}/ws") as ws:
                await ws.send_str("{not json")
                await ws.send_str("[" * 16000)  # nested too deep for json: an error, not a dropped page
                await ws.send_bytes(b"\x00\x01")
                await ws.send_str(json.dumps({"type": "key", "slot": 42, "key": "i"}))
                for _ in range(3000):  # a flood of keys
                    await ws.send_str('{"type": "key", "slot": 0, "key": "i"}')
                errors = []
                deadline = time.monotonic() + 5
                while time.monotonic() < deadline and len(errors) < 4:
                    m = await ws.receive(timeout=5)
                    if m.type == aiohttp.WSMsgType.TEXT and json.loads(m.data)["type"] == "error":
                        errors.append(json.loads(m.data)["text"])
                assert sum("JSON object" in e for e in errors) == 2 and any("JSON text" in e for e in errors)
                assert any("slot 42 is not drivable" in e for e in errors)
                deadline = time.monotonic() + 5
                while model.teleop.keys_in < 3001 and time.monotonic() < deadline:
                    await asyncio.sleep(0.02)
                assert model.teleop.driver(0) is not None
            # the page closed: its slot gets one stop
            deadline = time.monotonic() + 5
            while model.teleop.driver(0) is not None and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            assert model.teleop.driver(0) is None
            assert model.tick(time.monotonic() + 10) == [(0, 0.0, 0.0)]
            async with s.ws_connect(f"http://127.0.0.1:{server.port}/ws") as ws:  # the server is still there
                assert json.loads((await ws.receive()).data)["type"] == "hello"
                await ws.send_str(json.dumps({"type": "key", "slot": 0, "key": "x" * 20000}))  # oversized
                while (m := await ws.receive(timeout=5)).type not in (
                    aiohttp.WSMsgType.CLOSE,
                    aiohttp.WSMsgType.CLOSED,
                ):
                    pass
                assert ws.close_code == 1009  # message too big: that page's connection only
            async with s.ws_connect(f"http://127.0.0.1:{server.port}/ws") as ws:
                assert json.loads((await ws.receive()).data)["type"] == "hello"

    _run(go())
    assert model.teleop.keys_in == 3001  # every key reached the gate (its rate limit: test_view_model.py)


def test_requests_from_another_site_are_refused():
    """A page of another site open in the same browser cannot drive the robot: a WebSocket with a
    foreign Origin, or a request for a foreign Host name (DNS rebinding), is refused."""
    from ppod_ros.tools.view.web import refusal

    assert refusal("127.0.0.1", "127.0.0.1:8080", None) is None  # a non-browser client
    assert refusal("127.0.0.1", "localhost:8080", "http://localhost:8080") is None  # our own page
    assert refusal("127.0.0.1", "[::1]:8080", "http://[::1]:8080") is None
    assert "Origin" in refusal("127.0.0.1", "127.0.0.1:8080", "http://evil.example")
    assert "Origin" in refusal("127.0.0.1", "127.0.0.1:8080", "null")  # a sandboxed or file:// page
    assert "Host" in refusal("127.0.0.1", "evil.example:8080", "http://evil.example:8080")  # rebinding
    assert "Host" in refusal("127.0.0.1", None, None)
    assert refusal("0.0.0.0", "robot-lab:8080", "http://robot-lab:8080") is None  # --host asked for it
    assert "Origin" in refusal("0.0.0.0", "robot-lab:8080", "http://evil.example")


def test_a_foreign_origin_gets_403_and_drives_nothing(served):
    model, server = served
    url = f"http://127.0.0.1:{server.port}"

    async def go():
        async with aiohttp.ClientSession() as s:
            with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                await s.ws_connect(url + "/ws", headers={"Origin": "http://evil.example"})
            assert e.value.status == 403
            async with s.get(url + "/", headers={"Host": "evil.example"}) as r:
                assert r.status == 403
            async with s.ws_connect(url + "/ws", headers={"Origin": url}) as ws:  # the page itself
                assert json.loads((await ws.receive()).data)["type"] == "hello"

    _run(go())
    assert server.refused == 2 and model.teleop.keys_in == 0


def test_a_capture_that_starts_slowly_leaves_the_page_heard(tmp_path):
    """Its runner is built in a thread; meanwhile the page's heartbeats and keys are read (a page
    unheard for 1.5 s has its robot stopped), and the start's answer comes when it is done."""
    import threading

    from ppod_ros.tools.view.model import CaptureController

    go = threading.Event()

    class Runner:
        def __init__(self, writer, slot, keys):
            from ppod_ros.core.sessions.capture import CaptureSession

            class Port:
                def publish_twist(self, *a): ...

                def request_reset(self):
                    return False

                def log(self, text): ...

            self.capture = CaptureSession(writer, Port(), n=1, slot=slot, keys=keys)

        def spin(self): ...

        def close(self): ...

    def slow(writer, slot, keys):
        assert go.wait(10)
        return Runner(writer, slot, keys)

    model = ViewModel(capture=CaptureController(tmp_path / "demos", slow, "toy", timeout=30.0))
    model.teleop.drivable = {0}
    server = WebServer(model, "127.0.0.1", 0, state_period=0.05, frame_period=0.02)
    server.start()

    async def go_page():
        async with aiohttp.ClientSession() as s:
            async with s.ws_connect(f"http://127.0.0.1:{server.port}/ws") as ws:
                client = json.loads((await ws.receive()).data)["client"]
                await ws.send_str(json.dumps({"type": "capture", "action": "start", "slot": 0}))
                await asyncio.sleep(0.3)
                before = model.teleop.heard_at.get(client, -1.0)
                await ws.send_str(json.dumps({"type": "alive"}))
                deadline = time.monotonic() + 5
                while model.teleop.heard_at.get(client, -1.0) == before and time.monotonic() < deadline:
                    await asyncio.sleep(0.02)
                assert model.teleop.heard_at[client] > before and model.capture.state == "starting"
                go.set()
                while True:
                    m = json.loads((await ws.receive(timeout=5)).data)
                    if m["type"] in ("ok", "error"):
                        break
                assert m == {"type": "ok", "text": "capture start"} and model.capture.state == "running"

    try:
        _run(go_page())
    finally:
        go.set()
        server.stop()
