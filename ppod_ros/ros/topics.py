"""The topic, service and QoS table of the ROS 2 stack, in one place.

Nodes, the topic tools, the tests and the docs all read this table. Per-slot names are *relative*
(resolved inside the slot's namespace ``/<slot_prefix><k>``, e.g. ``/env0/step``), so
``--ros-args -r __ns:=/robot`` and ``-r step:=...`` remapping work; global names start with ``/``.

QoS (DESIGN.md §3): training traffic is reliable, keep-last, volatile. Lockstep keeps at most one
message per slot in flight between the source and the learner, but the replay node records the
same stream passively, outside the lockstep loop: the deep queue (:data:`TRAINING_DEPTH`) lets it
fall that many steps behind (CPU contention on a small machine) without losing a step; a step it
loses anyway only drops the partial episode it belongs to. Samples are kept only until every
reader acknowledged them, so the depth costs memory only while a reader lags. Sensor-data QoS
(best effort) only for preview streams. ``cmd_vel`` is subscribed best effort so that reliable and best-effort tele-op
publishers both match (a best-effort subscription matches either).

``python -m ppod_ros.ros.topics --markdown`` prints the tables for the README / docs/ros.md
(``--parameters``: the node parameter tables).

This module imports rclpy lazily: the table itself is plain data.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

# --- QoS profiles ---------------------------------------------------------------------------
TRAINING_DEPTH = 1000

QOS_DESCRIPTIONS = {
    "training": f"reliable, keep last {TRAINING_DEPTH}, volatile",
    "preview": "sensor data: best effort, keep last 5, volatile",
    "teleop": "best effort, keep last 1, volatile (matches reliable and best-effort publishers)",
    "diagnostics": "reliable, keep last 10, volatile (the ROS default, as diagnostic_aggregator uses)",
    "service": "services default",
}


def qos(kind: str):
    """The rclpy ``QoSProfile`` for one of the kinds in :data:`QOS_DESCRIPTIONS`."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if kind == "training":
        return QoSProfile(
            reliability=ReliabilityPolicy.RELIABLE,
            history=HistoryPolicy.KEEP_LAST,
            depth=TRAINING_DEPTH,
            durability=DurabilityPolicy.VOLATILE,
        )
    if kind == "preview":
        return qos_profile_sensor_data
    if kind == "teleop":
        return QoSProfile(
            reliability=ReliabilityPolicy.BEST_EFFORT,
            history=HistoryPolicy.KEEP_LAST,
            depth=1,
            durability=DurabilityPolicy.VOLATILE,
        )
    if kind == "diagnostics":
        return QoSProfile(
            reliability=ReliabilityPolicy.RELIABLE,
            history=HistoryPolicy.KEEP_LAST,
            depth=10,
            durability=DurabilityPolicy.VOLATILE,
        )
    raise KeyError(f"unknown QoS kind '{kind}' (known: {', '.join(QOS_DESCRIPTIONS)})")


def quiet_events(kind: str):
    """Event callbacks without rclpy's default "incompatible QoS / type" handlers, for the hot
    per-slot endpoints.

    rclpy adds two event handlers to every publisher and subscription by default, and the
    executor rebuilds its wait set with all of them on every wait: with 8 slots that is ~80 extra
    entities per wait and cost a third of the lockstep rate. The per-slot training topics are
    reliable publishers, which every subscriber QoS matches, so the default warnings have nothing
    to report there. ``kind``: ``'pub'`` or ``'sub'``.
    """
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    if kind == "pub":
        return PublisherEventCallbacks(use_default_callbacks=False)
    return SubscriptionEventCallbacks(use_default_callbacks=False)


def training_publisher(node, msg_type, prefix: str, slot: int, key: str):
    """A per-slot training publisher: relative topic ``<prefix><slot>/<key>``, reliable QoS, no
    default event handlers."""
    return node.create_publisher(
        msg_type, slot_topic(prefix, slot, key), qos("training"), event_callbacks=quiet_events("pub")
    )


def training_subscription(node, msg_type, prefix: str, slot: int, key: str, callback):
    """A per-slot training subscription delivering serialized messages (the codecs decode the
    bytes; rclpy's own deserialization was the hot spot), reliable QoS, no default event handlers."""
    return node.create_subscription(
        msg_type,
        slot_topic(prefix, slot, key),
        callback,
        qos("training"),
        event_callbacks=quiet_events("sub"),
        raw=True,
    )


# --- the table ------------------------------------------------------------------------------
@dataclass(frozen=True)
class TopicSpec:
    key: str  # short name used in code
    name: str  # relative (per slot) or absolute (global) topic name
    type: str  # 'pkg/msg/Type'
    qos: str  # a key of QOS_DESCRIPTIONS
    publishers: tuple[str, ...]
    subscribers: tuple[str, ...]
    description: str
    encoding: str = ""

    @property
    def per_slot(self) -> bool:
        return not self.name.startswith("/")


@dataclass(frozen=True)
class ServiceSpec:
    key: str
    name: str
    type: str  # 'pkg/srv/Type'
    servers: tuple[str, ...]
    clients: tuple[str, ...]
    description: str

    @property
    def per_slot(self) -> bool:
        return not self.name.startswith("/")


TOPICS: dict[str, TopicSpec] = {
    t.key: t
    for t in (
        TopicSpec(
            "image",
            "camera/image_raw",
            "sensor_msgs/msg/Image",
            "training",
            ("sim_node", "replay_node"),
            ("learner_node", "replay_node", "`ppod demos record`", "`ppod view` (best effort, throttled)"),
            "observation s_t of camera tasks",
            "`rgb8`, H x W x 3, `header.stamp.sec` = episode uid, `header.stamp.nanosec` = t, "
            "`header.frame_id` = `camera`",
        ),
        TopicSpec(
            "state",
            "state",
            "std_msgs/msg/Float64MultiArray",
            "training",
            ("sim_node", "replay_node"),
            ("learner_node", "replay_node", "`ppod demos record`", "`ppod view` (best effort, throttled)"),
            "observation s_t of vector-state tasks",
            "`data` = [episode_uid, t, obs_0, ..., obs_{D-1}], empty layout",
        ),
        TopicSpec(
            "step",
            "step",
            "std_msgs/msg/Float64MultiArray",
            "training",
            ("sim_node", "replay_node"),
            ("learner_node", "replay_node", "`ppod demos record`", "`ppod view` (a capture)"),
            "step record of s_t: what led there",
            "`data` = [episode_uid, t, reward r_t, terminated, truncated, behaviour_logp, "
            "a_{t-1}...]; flags 0/1; no action values at t = 0; replays report logp 0",
        ),
        TopicSpec(
            "action",
            "action",
            "std_msgs/msg/Float64MultiArray",
            "training",
            ("learner_node",),
            ("sim_node", "replay_node"),
            "the learner's answer to step (episode, t)",
            "`data` = [episode_uid, t, logp, value V(s_t), a_t...]; discrete: one value, the index",
        ),
        TopicSpec(
            "cmd_vel",
            "cmd_vel",
            "geometry_msgs/msg/Twist",
            "teleop",
            ("`ppod demos record`", "`ppod view`", "any tele-operator"),
            ("sim_node",),
            "tele-op velocity command (sim_node mode `realtime`)",
            "`linear.x` forward/backward, `angular.z` left (+) / right (-), "
            "mapped by `ppod_ros.envs.teleop.twist_to_action`",
        ),
        TopicSpec(
            "preview",
            "camera/preview",
            "sensor_msgs/msg/Image",
            "preview",
            ("sim_node",),
            ("`ppod view`", "viewers"),
            "throttled camera preview for humans (sim_node `preview_hz` > 0)",
            "`rgb8`, same stamp convention as `camera/image_raw`",
        ),
        TopicSpec(
            "diagnostics",
            "/diagnostics",
            "diagnostic_msgs/msg/DiagnosticArray",
            "diagnostics",
            ("learner_node", "replay_node", "sim_node"),
            ("learner_node", "replay_node (the sims' slots)", "`ppod view`", "monitors"),
            "training statistics (rho, phi, sizes of D_R and D_V, D_V priorities, success rate, fps, losses, "
            "per-slot source, episode and t)",
            "one `DiagnosticStatus` per node (`name` = `ppod/<node>`), values as key/value strings",
        ),
    )
}

SERVICES: dict[str, ServiceSpec] = {
    s.key: s
    for s in (
        ServiceSpec(
            "reset",
            "reset",
            "std_srvs/srv/Trigger",
            ("sim_node",),
            ("replay_node", "`ppod demos record`", "`ppod view` (a capture)"),
            "start a live episode in the slot (reset the env, publish s_0); `message` = the episode "
            "uid, `success` false if the slot cannot start one",
        ),
    )
}

OBS_TOPIC = {"image": TOPICS["image"], "state": TOPICS["state"]}


def slot_namespace(prefix: str, slot: int) -> str:
    """The namespace of slot ``slot``: ``'env3'`` for prefix ``'env'``."""
    return f"{prefix}{slot}"


def slot_topic(prefix: str, slot: int, key: str) -> str:
    """Relative name of a per-slot topic/service of ``slot`` inside the node's namespace."""
    spec = TOPICS.get(key) or SERVICES[key]
    if not spec.per_slot:
        return spec.name
    return f"{slot_namespace(prefix, slot)}/{spec.name}"


def msg_class(type_name: str):
    """Import a message / service class from ``'pkg/msg/Type'`` (or ``'pkg/srv/Type'``)."""
    import importlib

    parts = type_name.split("/")
    if len(parts) == 2:  # 'pkg/Type' shorthand
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] not in ("msg", "srv", "action") or not all(parts):
        raise ValueError(f"'{type_name}' is not a ROS interface type like 'std_msgs/msg/String'")
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
    except ImportError as exc:
        raise ValueError(f"interface package '{pkg}' is not installed ({exc})") from None
    try:
        return getattr(module, name)
    except AttributeError:
        raise ValueError(f"'{pkg}/{kind}' has no type '{name}'") from None


# --- documentation --------------------------------------------------------------------------
def markdown() -> str:
    lines = [
        "Per-slot names are relative to the slot namespace `/<slot_prefix><k>` (default `/env0`, "
        "`/env1`, ...); names starting with `/` are global.",
        "",
        "| topic | type | QoS | publishers | subscribers | content |",
        "|---|---|---|---|---|---|",
    ]
    for t in TOPICS.values():
        name = t.name if not t.per_slot else f"`<slot>/{t.name}`"
        name = name if name.startswith("`") else f"`{name}`"
        content = t.description + (f": {t.encoding}" if t.encoding else "")
        lines.append(
            f"| {name} | `{t.type}` | {t.qos} | {', '.join(t.publishers)} | {', '.join(t.subscribers)} | {content} |"
        )
    lines += ["", "| service | type | server | client | does |", "|---|---|---|---|---|"]
    for s in SERVICES.values():
        lines.append(
            f"| `<slot>/{s.name}` | `{s.type}` | {', '.join(s.servers)} | {', '.join(s.clients)} | {s.description} |"
        )
    lines += ["", "| QoS | profile |", "|---|---|"]
    used = {t.qos for t in TOPICS.values()}
    for k, d in QOS_DESCRIPTIONS.items():
        if k in used:
            lines.append(f"| {k} | {d} |")
    return "\n".join(lines)


class StepPublishers:
    """The per-slot ``<obs>`` and ``step`` publishers of a step source (the simulator, or the replay
    node serving a replay). :meth:`publish` sends the observation first, so a receiver that pairs
    by key gets the record as the second half, and keeps the encoded bytes: :meth:`republish`
    re-sends them (an unanswered step), :meth:`last_obs` serves the preview."""

    def __init__(self, node, codec, prefix: str, slots):
        from std_msgs.msg import Float64MultiArray

        from ppod_ros.ros import codecs as rc

        self._encode_step = rc.encode_step
        self.codec = codec
        self.obs = {k: training_publisher(node, codec.msg_type, prefix, k, codec.kind) for k in slots}
        self.step = {k: training_publisher(node, Float64MultiArray, prefix, k, "step") for k in slots}
        self.last: dict[int, tuple] = {}  # slot -> (key, obs bytes, step bytes)

    def publish(self, slot: int, step) -> None:
        last = self.last.get(slot)
        if last is None or last[0] != step.key:
            last = (
                step.key,
                self.codec.encode(step.episode, step.t, step.obs, raw=True),
                self._encode_step(step, raw=True),
            )
            self.last[slot] = last
        self.republish(slot)

    def republish(self, slot: int) -> None:
        _, obs_msg, step_msg = self.last[slot]
        self.obs[slot].publish(obs_msg)
        self.step[slot].publish(step_msg)

    def last_obs(self, slot: int):
        return self.last[slot][1] if slot in self.last else None


GENERATED = {
    "<!-- BEGIN generated: python -m ppod_ros.ros.topics --markdown -->": "markdown",
    "<!-- BEGIN generated: python -m ppod_ros.ros.topics --parameters -->": "parameters",
}
END_MARK = "<!-- END generated -->"


def write_docs(path: Path) -> int:
    """Replace every generated block of ``path`` with the current tables."""
    from ppod_ros.ros.params import parameters_markdown

    text = path.read_text()
    for begin, kind in GENERATED.items():
        i = text.find(begin)
        if i < 0:
            continue
        j = text.index(END_MARK, i)
        body = markdown() if kind == "markdown" else parameters_markdown()
        text = f"{text[: i + len(begin)]}\n{body}\n{text[j:]}"
    path.write_text(text)
    print(f"updated the generated tables of {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ppod_ros.ros.topics", description=__doc__.split("\n")[0])
    p.add_argument("--markdown", action="store_true", help="print the topic/service/QoS tables")
    p.add_argument("--parameters", action="store_true", help="print the node parameter tables")
    p.add_argument(
        "--write-docs", metavar="FILE", nargs="+", help="rewrite the generated blocks of these files in place"
    )
    args = p.parse_args(argv)
    if args.write_docs:
        for f in args.write_docs:
            write_docs(Path(f))
        return 0
    if args.markdown or args.parameters:
        if args.markdown:
            print(markdown())
        if args.parameters:
            from ppod_ros.ros.params import parameters_markdown

            print(("\n" if args.markdown else "") + parameters_markdown())
    else:
        for t in TOPICS.values():
            print(f"{t.name:<20} {t.type:<40} {t.qos}")
        for s in SERVICES.values():
            print(f"{s.name:<20} {s.type:<40} service")
    return 0


if __name__ == "__main__":
    sys.exit(main())
