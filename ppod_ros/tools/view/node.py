"""The rclpy side of ``ppod view``: a visible node ``ppod_view`` that listens to a running stack and
feeds :class:`ppod_ros.tools.view.model.ViewModel`; callback -> model, model -> publish.

* Slots are found on the graph (``/<slot_prefix><k>/...`` topics, re-checked every second), so a
  stack started by ``ppod launch`` or by hand, restarted or grown, is followed without a restart;
  ``--config`` only adds the slot prefix, the slot count and what a capture needs.
* Per slot it subscribes the camera or ``state``, always **best effort** and depth 1: a best-effort
  reader never holds up a reliable training writer. Messages arrive serialized and are decoded at
  most ``--fps`` times per second per slot (the model's throttle), so a training topic's full rate
  costs one cheap callback. ``--camera``: ``auto`` (default) shows ``camera/preview`` while the
  slot plays live and ``camera/image_raw`` while the replay node serves it a replay (the simulator's
  preview then still shows its own last frame) or when no preview is published; the
  ``camera/image_raw`` subscription exists only then (:meth:`ViewNode._update_raw`). ``preview``
  and ``raw`` use one topic only.
* ``/diagnostics`` (every node's status) feeds the badges, the schedule and the curves.
* ``<slot>/cmd_vel`` (``geometry_msgs/Twist``, the tele-op QoS) is published for the slots whose
  ``cmd_vel`` a realtime ``sim_node`` subscribes, at the model's rate (:class:`Teleop`).
* A capture from the page runs :class:`ppod_ros.tools.capture.CaptureNode`, the rclpy adapter of
  ``ppod demos record``, spun from this node's thread.
* The node and topic panel comes from the same graph queries as ``ppod node list`` / ``ppod topic
  list``; the rate of one topic at a time (the page picks it) is measured like ``ppod topic hz``,
  with a best-effort subscription.
"""

from __future__ import annotations

import re
import time
from collections import deque

from ppod_ros.tools.topic_tools import CliSession, hz_stats
from ppod_ros.tools.view.model import ViewModel

DISCOVERY_PERIOD = 1.0  # s between two looks at the graph (new slots, drivable slots, the panel)
GRAPH_PERIOD = 2.0  # s between two refreshes of the node and topic panel
TICK_PERIOD = 1.0 / 30.0  # s between two tele-op / capture ticks
PROBE_WINDOW = 10.0  # s of arrivals the probed topic's rate is computed over
RAW_LINGER = 2.0  # s an image_raw subscription outlives the need for it
IMAGE_KEYS = {
    "auto": ("camera/preview", "camera/image_raw"),
    "preview": ("camera/preview",),
    "raw": ("camera/image_raw",),
}


class _CaptureRunner:
    """A :class:`CaptureNode` as the model's :class:`CaptureRunner` (spun from the view's thread)."""

    def __init__(self, node):
        self.node, self.capture = node, node.capture

    def spin(self) -> None:
        for _ in range(20):  # deliver what is there, never wait
            self.node.session.spin(0.0)

    def close(self) -> None:
        self.node.close()


class ViewNode:
    def __init__(
        self,
        model: ViewModel,
        *,
        cfg=None,
        domain_id: int | None = None,
        slot_prefix: str = "env",
        camera: str = "auto",
        executor: str = "events",
    ):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import Twist
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import Image
        from std_msgs.msg import Float64MultiArray

        from ppod_ros.ros.topics import qos

        self.model, self.cfg, self.domain_id = model, cfg, domain_id
        self.prefix = cfg.ros.slot_prefix if cfg is not None else slot_prefix
        self.image_keys = IMAGE_KEYS[camera]
        model.camera.mode = camera
        self.session = CliSession(domain_id, node_name="ppod_view", executor=executor)
        self.node = self.session.node
        self.Twist, self.Image, self.Float64MultiArray = Twist, Image, Float64MultiArray
        self._deserialize = deserialize_message
        self._qos = qos
        self.listen_qos = QoSProfile(
            reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=1
        )  # best effort: never holds up a reliable training writer
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos("diagnostics"))
        self.subs: dict[tuple[int, str], object] = {}
        self.image_slots: set[int] = set()  # slots with camera topics
        self._raw_unwanted: dict[int, float] = {}  # slot -> since when its image_raw subscription is not wanted
        self.cmd_pub: dict[int, object] = {}
        self.twists_sent = 0
        self._slot_re = re.compile(
            "^/" + re.escape(self.prefix) + r"(\d+)/(camera/preview|camera/image_raw|state|cmd_vel)$"
        )
        self._probe: tuple[str, object] | None = None
        self._probe_stamps: deque = deque(maxlen=10000)
        self._graph_at = -1e9
        if cfg is not None:  # subscribe the configured slots at once (discovery adds any others)
            image = self._is_image_task(cfg)
            for k in range(int(cfg.num_envs)):
                if image:
                    self.image_slots.add(k)
                    self._subscribe(k, "camera/preview")
                else:
                    self._subscribe(k, "state")
        self.node.create_timer(DISCOVERY_PERIOD, self._discover)
        self.node.create_timer(TICK_PERIOD, self._tick)
        self._discover()

    @staticmethod
    def _is_image_task(cfg) -> bool:
        from ppod_ros.experiment import make_env
        from ppod_ros.ros.codecs import ObsCodec

        env = make_env(cfg)  # for its observation space only
        try:
            return ObsCodec.from_space(env.observation_space).kind == "image"
        finally:
            env.close()

    def capture_factory(self, writer, slot: int, keys):
        """The model's runner factory: the capture code of ``ppod demos record`` on ``slot``."""
        from ppod_ros.tools.capture import CaptureNode

        if self.cfg is None:
            raise RuntimeError("capture needs --config")
        node = CaptureNode(
            self.cfg,
            writer,
            slot=slot,
            teleop="none",
            n=1,
            domain_id=self.domain_id,
            pause=0.0,
            log=self.model.capture.log,
        )
        node.capture.keys = keys  # the page's keys, in the terminal keyboard's place
        return _CaptureRunner(node)

    # -- subscriptions --------------------------------------------------------------------------------
    def _subscribe(self, k: int, key: str) -> None:
        if (k, key) in self.subs or key == "cmd_vel":
            return
        if key.startswith("camera/"):
            self.image_slots.add(k)
            if key not in self.image_keys or key == "camera/image_raw":
                return  # image_raw: only while wanted (_update_raw)
        self._create(k, key)

    def _create(self, k: int, key: str) -> None:
        msg_type = self.Float64MultiArray if key == "state" else self.Image
        topic = f"{self.prefix}{k}/{key}"
        self.subs[(k, key)] = self.node.create_subscription(
            msg_type, topic, lambda raw, k=k, key=key: self._on_obs(k, key, raw), self.listen_qos, raw=True
        )

    def _on_obs(self, k: int, key: str, raw: bytes) -> None:
        model, now = self.model, time.monotonic()
        with model.lock:
            if not model.camera.shows(k, key, now) or not model.tiles.due(k, now):
                return  # throttled: a training topic's full rate costs only this check
            try:
                if key == "state":
                    msg = self._deserialize(raw, self.Float64MultiArray)
                    d = msg.data
                    if len(d) >= 2:
                        model.tiles.on_state(k, int(d[0]), int(d[1]), d[2:], now)
                else:
                    msg = self._deserialize(raw, self.Image)
                    st = msg.header.stamp
                    model.tiles.on_image(k, st.sec, st.nanosec, msg.height, msg.width, msg.encoding, msg.data, now)
            except Exception:  # noqa: BLE001 - a malformed message is counted, never fatal
                model.tiles.rejected += 1

    def _on_diagnostics(self, msg) -> None:
        now, wall = time.monotonic(), time.time()
        with self.model.lock:
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                self.model.status.on_status(st.name, st.message, values, now, wall)
        self._update_raw(now)  # a replay that just started shows at once

    def _update_raw(self, now: float) -> None:
        """Hold a ``camera/image_raw`` subscription exactly for the slots that need it now
        (:meth:`CameraChoice.wants_raw`); one that is no longer wanted goes after ``RAW_LINGER`` s
        (a replay followed by a replay keeps it)."""
        if "camera/image_raw" not in self.image_keys:
            return
        with self.model.lock:
            wanted = {k: self.model.camera.wants_raw(k, now) for k in self.image_slots}
        for k, want in wanted.items():
            have = (k, "camera/image_raw") in self.subs
            if want:
                self._raw_unwanted.pop(k, None)
                if not have:
                    self._create(k, "camera/image_raw")
            elif have and now - self._raw_unwanted.setdefault(k, now) >= RAW_LINGER:
                self.node.destroy_subscription(self.subs.pop((k, "camera/image_raw")))
                self._raw_unwanted.pop(k, None)

    # -- graph --------------------------------------------------------------------------------------------
    def _discover(self) -> None:
        node = self.node
        topics = node.get_topic_names_and_types()
        drivable = set()
        for name, _types in topics:
            m = self._slot_re.match(name)
            if m is None:
                continue
            k, key = int(m.group(1)), m.group(2)
            if key == "cmd_vel":
                if self._realtime_sim(name, f"/{self.prefix}{k}/step"):
                    drivable.add(k)
            elif node.count_publishers(name) > 0:
                self._subscribe(k, key)
        self._update_raw(time.monotonic())
        for k in drivable - set(self.cmd_pub):
            self.cmd_pub[k] = node.create_publisher(self.Twist, f"{self.prefix}{k}/cmd_vel", self._qos("teleop"))
        now = time.monotonic()
        graph_due = now - self._graph_at >= GRAPH_PERIOD
        panel = self._panel(topics) if graph_due else None
        with self.model.lock:
            self.model.teleop.set_drivable(drivable)
            if panel is not None:
                self._graph_at = now
                g = self.model.graph
                g.nodes, g.topics, g.updated = panel[0], panel[1], now
            probe = self.model.graph.probe
        self._update_probe(probe, topics)

    def _realtime_sim(self, cmd_vel: str, step: str) -> bool:
        """A realtime simulator serves the slot: one node subscribes its ``cmd_vel`` and publishes
        its ``step`` (any other ``cmd_vel`` listener, a logger or a test, is not one)."""
        node = self.node
        listeners = {(i.node_name, i.node_namespace) for i in node.get_subscriptions_info_by_topic(cmd_vel)}
        if not listeners:
            return False
        return any((i.node_name, i.node_namespace) in listeners for i in node.get_publishers_info_by_topic(step))

    def _panel(self, topics) -> tuple[list[str], list[dict]]:
        node = self.node
        nodes = sorted(
            ns.rstrip("/") + "/" + n
            for n, ns in node.get_node_names_and_namespaces()
            if not n.startswith("_") and "/_" not in ns
        )
        rows = [
            {
                "name": name,
                "types": list(types),
                "publishers": node.count_publishers(name),
                "subscribers": node.count_subscribers(name),
            }
            for name, types in sorted(topics)
        ]
        return nodes, rows

    def _update_probe(self, probe: str | None, topics) -> None:
        """Measure the rate of the topic the page picked (one at a time), like ``ppod topic hz``."""
        from ppod_ros.ros.topics import msg_class

        if self._probe is not None and self._probe[0] != probe:
            self.node.destroy_subscription(self._probe[1])
            self._probe = None
        if probe is not None and self._probe is None:
            types = dict((n, t) for n, t in topics).get(probe)
            if not types:
                return  # not (yet) on the graph
            try:
                cls = msg_class(types[0])
            except ValueError:
                return
            self._probe_stamps.clear()
            sub = self.node.create_subscription(
                cls, probe, lambda _m: self._probe_stamps.append(time.monotonic()), self.listen_qos, raw=True
            )
            self._probe = (probe, sub)
        if self._probe is not None:
            now = time.monotonic()
            recent = [s for s in self._probe_stamps if now - s <= PROBE_WINDOW]
            st = hz_stats(recent)
            with self.model.lock:
                self.model.graph.probe_hz = round(st[0], 3) if st else None
                self.model.graph.probe_window = len(recent)

    # -- tele-op and capture --------------------------------------------------------------------------------
    def _tick(self) -> None:
        for slot, lin, ang in self.model.tick(time.monotonic()):
            pub = self.cmd_pub.get(slot)
            if pub is None:
                continue
            msg = self.Twist()
            msg.linear.x, msg.angular.z = float(lin), float(ang)
            pub.publish(msg)
            self.twists_sent += 1

    # -- running ------------------------------------------------------------------------------------------------
    def spin(self, timeout: float) -> None:
        self.session.spin(timeout)

    def close(self) -> None:
        with self.model.lock:
            self.model.capture.close()
        self.session.close()
