"""``ppod view --foxglove``: the same channels for the Foxglove app, through foxglove-sdk's WebSocket
server (the optional ``foxglove`` extra).

Channels published (read from the view's model, so no second set of ROS subscriptions):

* ``/<prefix><k>/camera/preview``: ``foxglove.CompressedImage`` (JPEG), each new frame of the slot;
* ``/diagnostics``: JSON, every node's latest status with the badges and schedule, once per second.

Client publishing (``Capability.ClientPublish``, JSON): a client channel on ``/<prefix><k>/cmd_vel``
(what Foxglove's Teleop panel advertises, schema ``geometry_msgs/msg/Twist``) reaches the slot through
the same :class:`ppod_ros.tools.view.model.Teleop` gate as the page's keys: drivable slots only,
finite values, at most ``max_hz`` per slot; a client that goes away gets one stop.
"""

from __future__ import annotations

import json
import re
import time

FOXGLOVE_CLIENT_BASE = 1 << 30  # Foxglove client ids live apart from the page's
DIAGNOSTICS_PERIOD = 1.0


class FoxgloveMissing(RuntimeError):
    pass


def parse_twist(data: bytes) -> tuple[float, float]:
    """``(linear.x, angular.z)`` of a JSON ``geometry_msgs/Twist``; ``ValueError`` if it is not one."""
    d = json.loads(data)
    if not isinstance(d, dict):
        raise ValueError("a Twist is a JSON object")
    lin, ang = d.get("linear") or {}, d.get("angular") or {}
    if not isinstance(lin, dict) or not isinstance(ang, dict):
        raise ValueError("linear and angular are objects")
    return float(lin.get("x", 0.0)), float(ang.get("z", 0.0))


class FoxgloveBridge:
    def __init__(self, model, node=None, *, host: str = "127.0.0.1", port: int = 8765, prefix: str | None = None):
        try:
            import foxglove
            from foxglove.channels import CompressedImageChannel
            from foxglove.messages import CompressedImage, Timestamp
            from foxglove.websocket import Capability
        except ImportError:
            raise FoxgloveMissing(
                "--foxglove needs foxglove-sdk: pip install -c constraints.txt -e '.[foxglove]'"
            ) from None
        self.model = model
        self.prefix = prefix if prefix is not None else (node.prefix if node is not None else "env")
        self._slot_re = re.compile("^/?" + re.escape(self.prefix) + r"(\d+)/cmd_vel$")
        self._CompressedImage, self._Timestamp, self._ImageChannel = CompressedImage, Timestamp, CompressedImageChannel
        self.context = foxglove.Context()
        self.client_channels: dict[tuple[int, int], tuple[str, str]] = {}  # (client, channel) -> (topic, encoding)
        self.rejected = 0
        self.server = foxglove.start_server(
            name="ppod view",
            host=host,
            port=port,
            capabilities=[Capability.ClientPublish],
            supported_encodings=["json"],
            server_listener=self,
            context=self.context,
        )
        self.port = self.server.port
        self.images: dict[int, object] = {}
        self.sent_seq: dict[int, int] = {}
        self.diagnostics = foxglove.Channel("/diagnostics", message_encoding="json", context=self.context)
        self._diag_at = 0.0

    # -- server listener (called from the SDK's threads) ---------------------------------------------
    def on_client_advertise(self, client, channel) -> None:
        self.client_channels[(client.id, channel.id)] = (channel.topic, channel.encoding)

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self.client_channels.pop((client.id, client_channel_id), None)
        with self.model.lock:
            self.model.teleop.release(FOXGLOVE_CLIENT_BASE + client.id)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        topic, encoding = self.client_channels.get((client.id, client_channel_id), ("", ""))
        m = self._slot_re.match(topic)
        if m is None or encoding != "json":
            self.rejected += 1
            return
        try:
            lin, ang = parse_twist(data)
        except (ValueError, TypeError):
            self.rejected += 1
            return
        with self.model.lock:
            cid = FOXGLOVE_CLIENT_BASE + client.id
            if self.model.teleop.twist(cid, int(m.group(1)), lin, ang, time.monotonic()) is not None:
                self.rejected += 1

    # -- publishing (the view's main thread) ------------------------------------------------------------
    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        frames = []
        with self.model.lock:
            for slot, tile in self.model.tiles.tiles.items():
                if tile.kind == "image" and tile.seq != self.sent_seq.get(slot):
                    f = self.model.tiles.jpeg(slot)
                    if f is not None:
                        frames.append((slot, f))
            diag = None
            if now - self._diag_at >= DIAGNOSTICS_PERIOD:
                self._diag_at = now
                diag = self.model.status.snapshot(now)
        stamp = self._Timestamp.from_epoch_secs(time.time())
        for slot, (seq, _uid, _t, jpeg) in frames:
            ch = self.images.get(slot)
            if ch is None:
                topic = f"/{self.prefix}{slot}/camera/preview"
                ch = self.images[slot] = self._ImageChannel(topic, context=self.context)
            ch.log(self._CompressedImage(timestamp=stamp, frame_id="camera", data=jpeg, format="jpeg"))
            self.sent_seq[slot] = seq
        if diag is not None:
            self.diagnostics.log(json.dumps(diag))  # a str goes out as is (int keys become strings)

    def close(self) -> None:
        self.server.stop()
