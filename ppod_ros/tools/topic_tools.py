"""``ppod topic list|info|echo|hz`` and ``ppod node list``: the everyday parts of ``ros2 topic`` /
``ros2 node`` (ros2cli is not available from the wheels), on rclpy's graph API.

Output follows the ros2cli formats, so a ``ros2 topic`` user reads it without surprise:

* ``ppod topic list [-t] [-c]``           one topic per line (``-t``: ``[type]``; ``-c``: count)
* ``ppod topic info NAME [-v]``           type, publisher and subscription counts; ``-v``: every
                                          endpoint with node, GID and QoS profile
* ``ppod topic echo NAME [TYPE] [--once] [--field F] [--truncate-length N]``
                                          messages as YAML, ``---`` between them; the type is taken
                                          from the graph when not given ('pkg/msg/Type')
* ``ppod topic hz NAME [--window N]``     receive rate every second (average, min, max, std dev)
* ``ppod node list [-a]``                 fully qualified node names

Every command takes ``--domain-id N`` (else ``$ROS_DOMAIN_ID``, else the project default) and runs
with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user set it.

Discovery. ``echo``, ``hz`` and ``info`` wait (``--timeout``, default 5 s) on the graph until the
topic has a publisher (the condition is re-checked every 50 ms, no fixed sleep); ``echo`` then subscribes with a
QoS compatible with every publisher (best effort if any publisher is, else reliable; transient
local if all are). ``list`` and ``node list`` have no condition to wait for: like ``ros2 topic
list`` without a daemon they spin a short, bounded time (``--spin-time``, default 2.5 s) and stop
early once the graph has not changed for 1 s after something other than this tool appeared and no
discovered endpoint still waits for its node's name.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import deque

BUILTIN_TOPICS = ("/parameter_events", "/rosout")
EXECUTORS = ("rclpy", "events")  # CliSession's executors (ppod_ros.ros.executor.LOOP_EXECUTORS)


# --- session ------------------------------------------------------------------------------------
class CliSession:
    """rclpy context + a node (hidden by default), with graph waits."""

    def __init__(self, domain_id: int | None, node_name: str | None = None, executor: str = "rclpy"):
        """``executor``: ``rclpy`` (its ``SingleThreadedExecutor``) or ``events`` (rclpy's
        experimental ``EventsExecutor``: C++ event queues, no wait set rebuilt in Python on every
        wake-up); see :func:`ppod_ros.ros.executor.make_executor`."""
        from ppod_ros.ros.environment import apply_ros_defaults, effective_domain_id

        if executor not in EXECUTORS:
            raise ValueError(f"executor {executor!r}: one of {', '.join(EXECUTORS)}")
        apply_ros_defaults(domain_id)
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        from ppod_ros.ros.executor import make_executor

        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(
            context=self.context, domain_id=effective_domain_id(), signal_handler_options=SignalHandlerOptions.NO
        )
        if node_name is None:  # hidden name (leading underscore), like ros2cli's own node
            self.node = rclpy.create_node(
                f"_ppod_cli_{os.getpid()}", context=self.context, start_parameter_services=False, enable_rosout=False
            )
        else:
            self.node = rclpy.create_node(node_name, context=self.context)
        self.executor = make_executor(self.context, executor)
        self.executor.add_node(self.node)

    def spin(self, timeout: float) -> None:
        self.executor.spin_once(timeout_sec=max(0.0, timeout))

    def wait_for(self, predicate, timeout: float, step: float = 0.05):
        """Spin until ``predicate()`` (a graph query) returns something truthy, or ``timeout``
        passes; re-checked on every executor wake-up and at least every ``step`` seconds.
        Returns the last result."""
        deadline = time.monotonic() + timeout
        result = predicate()
        while not result and time.monotonic() < deadline:
            self.spin(min(step, deadline - time.monotonic()))
            result = predicate()
        return result

    def pending_endpoints(self) -> bool:
        """Some endpoint is known whose node is not (yet): discovery is still under way."""
        for name, _types in self.node.get_topic_names_and_types():
            for info in self.node.get_publishers_info_by_topic(name) + self.node.get_subscriptions_info_by_topic(name):
                if info.node_name.startswith("_NODE_NAME_UNKNOWN"):
                    return True
        return False

    def settle(self, spin_time: float, snapshot, quiet: float = 1.0) -> None:
        """Bounded discovery spin for ``list``: stop once ``snapshot()`` has been stable for
        ``quiet`` s after it first showed something and no endpoint waits for its node's name,
        or after ``spin_time``."""
        deadline = time.monotonic() + spin_time
        last, since = snapshot(), time.monotonic()
        while time.monotonic() < deadline:
            self.spin(0.05)
            now_snap = snapshot()
            if now_snap != last:
                last, since = now_snap, time.monotonic()
            elif now_snap and time.monotonic() - since > quiet and not self.pending_endpoints():
                return

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def _abs(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)")


# --- formatting --------------------------------------------------------------------------------
def _enum_name(value) -> str:
    name = getattr(value, "name", str(value))
    return name.upper()


def _duration(d) -> str:
    ns = getattr(d, "nanoseconds", None)
    if ns is None:
        return str(d)
    if ns >= 0x7FFFFFFFFFFFFFFF or ns == 9223372036854775807:
        return "Infinite"
    if ns == 0:
        return "Infinite"
    return f"{ns} nanoseconds"


def format_qos(q, indent: str = "  ") -> str:
    lines = [
        f"{indent}Reliability: {_enum_name(q.reliability)}",
        f"{indent}History (Depth): "
        + (
            f"{_enum_name(q.history)} ({q.depth})"
            if _enum_name(q.history) not in ("UNKNOWN", "SYSTEM_DEFAULT")
            else _enum_name(q.history)
        ),
        f"{indent}Durability: {_enum_name(q.durability)}",
        f"{indent}Lifespan: {_duration(q.lifespan)}",
        f"{indent}Deadline: {_duration(q.deadline)}",
        f"{indent}Liveliness: {_enum_name(q.liveliness)}",
        f"{indent}Liveliness lease duration: {_duration(q.liveliness_lease_duration)}",
    ]
    return "\n".join(lines)


def _gid(info) -> str:
    gid = getattr(info, "endpoint_gid", None)
    if gid is None:
        return "?"
    return ".".join(f"{b:02x}" for b in gid)


def format_endpoint(info) -> str:
    lines = [
        f"Node name: {info.node_name}",
        f"Node namespace: {info.node_namespace}",
        f"Topic type: {info.topic_type}",
    ]
    h = getattr(info, "topic_type_hash", None)
    if h is not None:
        lines.append(f"Topic type hash: {h}")
    lines += [
        f"Endpoint type: {_enum_name(info.endpoint_type)}",
        f"GID: {_gid(info)}",
        "QoS profile:",
        format_qos(info.qos_profile),
    ]
    return "\n".join(lines)


def to_plain(value, truncate_length: int = 128, no_arr: bool = False):
    """A message (or field value) as plain Python data, the way ``ros2 topic echo`` prints it."""
    if hasattr(value, "get_fields_and_field_types"):
        return {
            name: to_plain(getattr(value, name), truncate_length, no_arr) for name in value.get_fields_and_field_types()
        }
    if isinstance(value, (bytes, bytearray)):
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, str):
        return value
    if hasattr(value, "__len__") and not isinstance(value, dict):
        n = len(value)
        if no_arr:
            return f"<sequence type: {type(value).__name__}, length: {n}>"
        items = list(value[:truncate_length]) if truncate_length >= 0 and n > truncate_length else list(value)
        out = [to_plain(v, truncate_length, no_arr) for v in items]
        if truncate_length >= 0 and n > truncate_length:
            out.append("...")
        return out
    if hasattr(value, "item"):  # numpy scalar
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return value
    return value


def message_to_yaml(msg, truncate_length: int = 128, no_arr: bool = False) -> str:
    import yaml

    data = to_plain(msg, truncate_length, no_arr)
    if not isinstance(data, dict):
        return (
            yaml.safe_dump(data, default_flow_style=False, sort_keys=False, width=10**6)
            .rstrip("\n")
            .removesuffix("\n...")
        )
    return yaml.safe_dump(data, default_flow_style=False, sort_keys=False, width=10**6).rstrip("\n")


def get_field(msg, path: str):
    value = msg
    for part in [p for p in path.split(".") if p]:
        if hasattr(value, "get_fields_and_field_types") and part in value.get_fields_and_field_types():
            value = getattr(value, part)
        else:
            try:
                value = value[int(part)]
            except (ValueError, TypeError, IndexError):
                raise KeyError(f"no field '{part}' in '{path}'") from None
    return value


# --- topic commands -------------------------------------------------------------------------------
def _topic_types(session: CliSession, name: str) -> list[str]:
    for n, types in session.node.get_topic_names_and_types():
        if n == name:
            return list(types)
    return []


def _wait_for_publisher(session: CliSession, name: str, timeout: float):
    return session.wait_for(lambda: session.node.get_publishers_info_by_topic(name), timeout)


def cmd_list(args) -> int:
    s = CliSession(args.domain_id)
    try:
        own = set(BUILTIN_TOPICS)

        def snapshot():
            return tuple(sorted((n, tuple(t)) for n, t in s.node.get_topic_names_and_types() if n not in own))

        s.settle(args.spin_time, snapshot)
        topics = sorted(s.node.get_topic_names_and_types())
        if args.count_topics:
            print(len(topics))
            return 0
        for name, types in topics:
            print(f"{name} [{', '.join(types)}]" if args.show_types else name)
        return 0
    finally:
        s.close()


def cmd_info(args) -> int:
    s = CliSession(args.domain_id)
    name = _abs(args.topic_name)
    try:
        found = s.wait_for(lambda: _topic_types(s, name), args.timeout)
        if not found:
            print(f"Unknown topic '{name}'", file=sys.stderr)
            return 1

        def endpoints():
            pubs = s.node.get_publishers_info_by_topic(name)
            subs = s.node.get_subscriptions_info_by_topic(name)
            known = all(not i.node_name.startswith("_NODE_NAME_UNKNOWN") for i in pubs + subs)
            return (pubs, subs) if known or not args.verbose else None

        # endpoint discovery can precede the node names (ros_discovery_info): wait briefly for them
        pubs, subs = s.wait_for(endpoints, min(args.timeout, 2.0)) or (
            s.node.get_publishers_info_by_topic(name),
            s.node.get_subscriptions_info_by_topic(name),
        )
        print(f"Type: {', '.join(found)}")
        if args.verbose:
            print()
        print(f"Publisher count: {len(pubs)}")
        if args.verbose:
            print()
            for info in pubs:
                print(format_endpoint(info))
                print()
        print(f"Subscription count: {len(subs)}")
        if args.verbose:
            print()
            for info in subs:
                print(format_endpoint(info))
                print()
        return 0
    finally:
        s.close()


def _compatible_qos(pubs, depth: int = 10):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = ReliabilityPolicy.RELIABLE
    dur = DurabilityPolicy.VOLATILE
    if pubs:
        if any(p.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for p in pubs):
            rel = ReliabilityPolicy.BEST_EFFORT
        if all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs):
            dur = DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(reliability=rel, durability=dur, history=HistoryPolicy.KEEP_LAST, depth=depth)


def _resolve_type(s: CliSession, name: str, given: str | None, timeout: float):
    from ppod_ros.ros.topics import msg_class

    if given:
        return msg_class(given), given
    types = s.wait_for(lambda: _topic_types(s, name), timeout)
    if not types:
        raise LookupError(
            f"could not determine the type of '{name}' (no such topic after "
            f"{timeout:g} s; pass the type as 'pkg/msg/Type')"
        )
    if len(types) > 1:
        raise LookupError(f"'{name}' has several types {types}: pass one explicitly")
    return msg_class(types[0]), types[0]


def cmd_echo(args) -> int:
    s = CliSession(args.domain_id)
    name = _abs(args.topic_name)
    try:
        try:
            cls, _ = _resolve_type(s, name, args.message_type, args.timeout)
        except (LookupError, ValueError) as exc:
            print(f"ppod topic echo: {exc}", file=sys.stderr)
            return 1
        pubs = _wait_for_publisher(s, name, args.timeout) or []
        got = deque()
        s.node.create_subscription(cls, name, lambda m: got.append(m), _compatible_qos(pubs))
        n = 0
        deadline = time.monotonic() + args.timeout if args.once else None
        while s.rclpy.ok(context=s.context):
            s.spin(0.1)
            while got:
                msg = got.popleft()
                try:
                    value = get_field(msg, args.field) if args.field else msg
                except KeyError as exc:
                    print(f"ppod topic echo: {exc}", file=sys.stderr)
                    return 1
                print(message_to_yaml(value, args.truncate_length, args.no_arr))
                print("---", flush=True)
                n += 1
                if args.once:
                    return 0
            if deadline is not None and time.monotonic() > deadline:
                print(f"ppod topic echo: no message on '{name}' within {args.timeout:g} s", file=sys.stderr)
                return 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        s.close()


def hz_stats(stamps) -> tuple[float, float, float, float] | None:
    """(rate, min, max, std dev) of the intervals between receive times (seconds)."""
    if len(stamps) < 2:
        return None
    ts = list(stamps)
    d = [b - a for a, b in zip(ts, ts[1:])]
    mean = sum(d) / len(d)
    if mean <= 0:
        return None
    std = math.sqrt(sum((x - mean) ** 2 for x in d) / len(d))
    return 1.0 / mean, min(d), max(d), std


def hz_line(stamps, new: int) -> str:
    """What ``ppod topic hz`` prints each second, as ``ros2 topic hz`` does: ``new`` messages came
    since the last line; none (a publisher that stopped) is said, not the old window's rate again."""
    if stamps and not new:
        return "no new messages"
    st = hz_stats(stamps)
    if st is None:  # fewer than two messages: no interval yet
        return "waiting for messages"
    rate, mn, mx, sd = st
    return f"average rate: {rate:.3f}\n\tmin: {mn:.3f}s max: {mx:.3f}s std dev: {sd:.5f}s window: {len(stamps)}"


def cmd_hz(args) -> int:
    s = CliSession(args.domain_id)
    name = _abs(args.topic_name)
    try:
        try:
            cls, _ = _resolve_type(s, name, args.message_type, args.timeout)
        except (LookupError, ValueError) as exc:
            print(f"ppod topic hz: {exc}", file=sys.stderr)
            return 1
        pubs = _wait_for_publisher(s, name, args.timeout) or []
        stamps: deque = deque(maxlen=args.window)
        received = [0]

        def on_msg(_m) -> None:
            stamps.append(time.monotonic())
            received[0] += 1

        s.node.create_subscription(cls, name, on_msg, _compatible_qos(pubs), raw=True)
        end = time.monotonic() + args.duration if args.duration else None
        next_print = time.monotonic() + 1.0
        printed, seen, last = False, 0, ""
        while s.rclpy.ok(context=s.context) and (end is None or time.monotonic() < end):
            s.spin(min(0.1, max(0.0, next_print - time.monotonic())))
            if time.monotonic() >= next_print:
                next_print += 1.0
                line = hz_line(stamps, received[0] - seen)
                seen = received[0]
                if line != last or line.startswith("average rate"):  # a silence is said once
                    print(line, flush=True)
                last = line
                printed = printed or line.startswith("average rate")
        return 0 if printed or not args.duration else 1
    except KeyboardInterrupt:
        return 0
    finally:
        s.close()


def topic_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod topic", description="Inspect topics (like `ros2 topic`).")
    sub = ap.add_subparsers(dest="verb", required=True)

    p = sub.add_parser("list", help="list topics")
    p.add_argument("-t", "--show-types", action="store_true", help="also show the types")
    p.add_argument("-c", "--count-topics", action="store_true", help="only print the number of topics")
    p.add_argument("--spin-time", type=float, default=2.5, help="longest discovery wait in seconds (default 2.5)")
    _common(p)
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("info", help="type, publishers and subscriptions of a topic")
    p.add_argument("topic_name")
    p.add_argument("-v", "--verbose", action="store_true", help="every endpoint with node, GID and QoS")
    p.add_argument("--timeout", type=float, default=5.0, help="discovery wait in seconds (default 5)")
    _common(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("echo", help="print the messages of a topic")
    p.add_argument("topic_name")
    p.add_argument("message_type", nargs="?", help="'pkg/msg/Type' (default: from the graph)")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--field", help="print only this field (dotted path, e.g. header.stamp)")
    p.add_argument(
        "--truncate-length",
        "-l",
        type=int,
        default=128,
        help="longest array / string shown (default 128; -1: everything)",
    )
    p.add_argument("--no-arr", action="store_true", help="do not print array fields")
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        help="discovery wait, and with --once the wait for the message (default 5)",
    )
    _common(p)
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("hz", help="print the receive rate of a topic")
    p.add_argument("topic_name")
    p.add_argument("message_type", nargs="?", help="'pkg/msg/Type' (default: from the graph)")
    p.add_argument("--window", "-w", type=int, default=10000, help="intervals averaged (default 10000)")
    p.add_argument(
        "--duration", type=float, default=0.0, help="stop after this many seconds (default: run until Ctrl-C)"
    )
    p.add_argument("--timeout", type=float, default=5.0, help="discovery wait in seconds (default 5)")
    _common(p)
    p.set_defaults(func=cmd_hz)

    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"ppod topic {args.verb}: {exc}", file=sys.stderr)
        return 2


# --- node commands -------------------------------------------------------------------------------
def cmd_node_list(args) -> int:
    s = CliSession(args.domain_id)
    try:
        me = s.node.get_fully_qualified_name()

        def names():
            out = []
            for n, ns in s.node.get_node_names_and_namespaces():
                fq = ns.rstrip("/") + "/" + n
                if fq == me:
                    continue
                if not args.all and (n.startswith("_") or "/_" in ns):
                    continue
                out.append(fq)
            return tuple(sorted(out))

        s.settle(args.spin_time, names)
        found = names()
        if args.count_nodes:
            print(len(found))
        else:
            for fq in found:
                print(fq)
        return 0
    finally:
        s.close()


def node_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod node", description="Inspect nodes (like `ros2 node`).")
    sub = ap.add_subparsers(dest="verb", required=True)
    p = sub.add_parser("list", help="list running nodes")
    p.add_argument("-a", "--all", action="store_true", help="also hidden nodes (names starting with '_')")
    p.add_argument("-c", "--count-nodes", action="store_true", help="only print the number of nodes")
    p.add_argument("--spin-time", type=float, default=2.5, help="longest discovery wait in seconds (default 2.5)")
    _common(p)
    p.set_defaults(func=cmd_node_list)
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"ppod node {args.verb}: {exc}", file=sys.stderr)
        return 2
