"""``ppod view --foxglove`` without ROS: foxglove-sdk's WebSocket server publishes the view's camera
frames and diagnostics, and a client's ``cmd_vel`` channel (what Foxglove's Teleop panel
advertises) reaches the same tele-op gate as the page's keys. Speaks the Foxglove WebSocket
protocol with aiohttp, in process on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import struct
import time

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="optional: pip install -c constraints.txt -e '.[foxglove]'")
aiohttp = pytest.importorskip("aiohttp", reason="ppod view needs the view extra: pip install -e '.[view]'")

from ppod_ros.tools.view.foxglove_bridge import FOXGLOVE_CLIENT_BASE, FoxgloveBridge, parse_twist  # noqa: E402
from ppod_ros.tools.view.model import ViewModel  # noqa: E402

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


def test_parse_twist():
    assert parse_twist(b'{"linear": {"x": 0.5, "y": 0, "z": 0}, "angular": {"x": 0, "y": 0, "z": -1}}') == (0.5, -1.0)
    for bad in (b"[]", b'{"linear": 3}', b"nope"):
        with pytest.raises((ValueError, TypeError)):
            parse_twist(bad)


def test_bridge_publishes_frames_and_takes_cmd_vel():
    model = ViewModel()
    model.teleop.drivable = {0}
    with model.lock:
        model.tiles.on_image(0, 5, 1, 4, 4, "rgb8", np.full((4, 4, 3), 120, np.uint8).tobytes(), time.monotonic())
    bridge = FoxgloveBridge(model, host="127.0.0.1", port=0, prefix="env")
    try:
        bridge.tick(0.0)  # creates the slot's image channel and the diagnostics message

        async def go():
            async with aiohttp.ClientSession() as s:
                async with s.ws_connect(f"http://127.0.0.1:{bridge.port}/", protocols=SUBPROTOCOLS) as ws:
                    channels = {}
                    deadline = time.monotonic() + 10
                    while "/env0/camera/preview" not in channels and time.monotonic() < deadline:
                        m = await ws.receive(timeout=10)
                        if m.type == aiohttp.WSMsgType.TEXT:
                            d = json.loads(m.data)
                            if d.get("op") == "advertise":
                                channels.update({c["topic"]: c for c in d["channels"]})
                    assert "/env0/camera/preview" in channels and "/diagnostics" in channels
                    ch = channels["/env0/camera/preview"]
                    sub = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}
                    await ws.send_str(json.dumps(sub))
                    await ws.send_str(
                        json.dumps(
                            {
                                "op": "advertise",
                                "channels": [
                                    {
                                        "id": 3,
                                        "topic": "/env0/cmd_vel",
                                        "encoding": "json",
                                        "schemaName": "geometry_msgs/msg/Twist",
                                    }
                                ],
                            }
                        )
                    )
                    await asyncio.sleep(0.3)  # the subscription is registered before the next frame
                    with model.lock:
                        model.tiles.on_image(
                            0, 5, 2, 4, 4, "rgb8", np.full((4, 4, 3), 30, np.uint8).tobytes(), time.monotonic()
                        )
                    bridge.tick(1.0)
                    twist = json.dumps({"linear": {"x": 0.5, "y": 0, "z": 0}, "angular": {"x": 0, "y": 0, "z": 1}})
                    await ws.send_bytes(b"\x01" + struct.pack("<I", 3) + twist.encode())
                    got = None
                    deadline = time.monotonic() + 10
                    while got is None and time.monotonic() < deadline:
                        m = await ws.receive(timeout=10)
                        if m.type == aiohttp.WSMsgType.BINARY and m.data[0] == 0x01:
                            sub_id = struct.unpack_from("<I", m.data, 1)[0]
                            if sub_id == 7:
                                got = m.data[13:]
                    assert got is not None and b"\xff\xd8" in got  # the JPEG inside the CompressedImage
                    deadline = time.monotonic() + 5
                    while model.teleop.driver(0) is None and time.monotonic() < deadline:
                        await asyncio.sleep(0.02)
                    assert (model.teleop.driver(0) or 0) >= FOXGLOVE_CLIENT_BASE  # a Foxglove client drives
                    assert model.tick(time.monotonic()) == [(0, 0.5, 1.0)]

        asyncio.run(asyncio.wait_for(go(), 30))
        assert bridge.rejected == 0
    finally:
        bridge.close()
