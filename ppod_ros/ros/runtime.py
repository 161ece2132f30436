"""What every node process shares: its start and clean shutdown, input-drop logging, diagnostics.

:func:`spin_node` is the body of each node's ``main(args=None)``: the project's ROS defaults (LOCALHOST
discovery unless the user set a range), ``rclpy.init``, the node, the executor from
:func:`ppod_ros.ros.executor.make_executor`, spinning until the node is finished or the process
gets SIGINT/SIGTERM, and the shutdown in the right order (``node.close()``, ``executor.shutdown()``,
``destroy_node``, ``rclpy.shutdown``). A bad configuration exits with code 2 and one line naming
the problem.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from ppod_ros.core.config import ConfigError
from ppod_ros.core.sessions.learner_run import STOPPED_EARLY
from ppod_ros.ros.environment import apply_ros_defaults
from ppod_ros.ros.executor import make_executor


class LogOnce:
    """Logs the first problem of each kind with what was wrong, then at most one line a kind every
    ``every`` s (a later, different fault of the same kind still shows), and counts them all."""

    def __init__(self, logger, every: float = 60.0, clock: Callable[[], float] = time.monotonic):
        self.logger, self.every, self.clock = logger, float(every), clock
        self.counts: dict[str, int] = {}
        self._logged: dict[str, tuple[float, int]] = {}  # kind -> (when last logged, count then)

    def __call__(self, kind: str, detail: str) -> None:
        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        now = self.clock()
        last = self._logged.get(kind)
        if last is None:
            self.logger.warning(
                f"dropped ({kind}): {detail} (further '{kind}' drops: at most a line every "
                f"{self.every:g} s, all counted in /diagnostics)"
            )
        elif now - last[0] >= self.every:
            self.logger.warning(f"dropped ({kind}): {detail} ({n - last[1] - 1} more since the last line)")
        else:
            return
        self._logged[kind] = (now, n)

    def total(self) -> int:
        return sum(self.counts.values())


def shutdown_logger(node: Node):
    """A logger for messages during shutdown (after SIGINT the context is gone and the node's own
    logger cannot publish to /rosout any more)."""
    if rclpy.ok(context=node.context):
        return node.get_logger()
    return rclpy.logging.get_logger(f"{node.get_name()}.shutdown")


def diagnostic_array(node: Node, name: str, message: str, values: dict[str, Any], level: int = 0) -> DiagnosticArray:
    """A ``diagnostic_msgs/DiagnosticArray`` with one status, ``values`` as key/value strings."""
    st = DiagnosticStatus()
    st.level = bytes([level])
    st.name = name
    st.message = message
    st.hardware_id = "ppod_ros"
    st.values = [KeyValue(key=str(k), value=f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in values.items()]
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = [st]
    return arr


class Heartbeat:
    """``say()`` every ``period`` s from a thread of its own, from :meth:`start` to :meth:`stop`:
    for a node whose executor thread is busy (the learner's update). ``say`` must read nothing that
    thread changes meanwhile (rclpy's publish is thread-safe)."""

    def __init__(self, period: float, say: Callable[[], None]):
        self.period, self.say = float(period), say
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.failures = 0

    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return  # beating already
        self._stop = threading.Event()  # its own: a thread that outlived a stop() keeps its set one
        self._thread = threading.Thread(target=self._run, args=(self._stop,), name="ppod-heartbeat", daemon=True)
        self._thread.start()

    def _run(self, stop: threading.Event) -> None:
        while not stop.wait(self.period):
            try:
                self.say()
            except Exception as exc:  # noqa: BLE001 - reported once; the beats go on
                self.failures += 1
                if self.failures == 1:
                    print(f"heartbeat failed: {exc!r}", file=sys.stderr)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0 * self.period + 1.0)
            self._thread = None


def spin_node(factory: Callable[[list[str]], Node], args: list[str] | None, name: str) -> int:
    """Run one node process; returns its exit code (``node.exit_code``, 2 for a configuration error,
    130 when stopped before the node was built).

    ``factory(args)`` builds the node. The node may define ``finished`` (spinning stops when it is
    true) and ``close()`` (called before the executor shuts down).
    """
    apply_ros_defaults()
    argv = list(sys.argv if args is None else args)
    rclpy.init(args=argv)
    node = None
    executor = None
    code = 0
    try:
        try:
            executor = make_executor()
            node = factory(argv)
        except (KeyboardInterrupt, ExternalShutdownException):
            return STOPPED_EARLY  # stopped while starting (a learner's BC fit takes minutes): not finished
        except (ConfigError, ValueError, TypeError, OSError) as exc:
            msg = f"{name}: cannot start: {exc}"
            try:
                rclpy.logging.get_logger(name).fatal(msg)
            except Exception:  # noqa: BLE001 - the logger itself may be gone
                logging.getLogger(name).error(msg)
            return 2
        executor.add_node(node)
        try:
            # spin_once() without a timeout: the executor then keeps its wait set between calls.
            while rclpy.ok(context=node.context) and not getattr(node, "finished", False):
                executor.spin_once()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            # rclpy can raise from a take that races with the shutdown of the context by SIGINT
            if rclpy.ok(context=node.context):
                raise
        code = int(getattr(node, "exit_code", 0) or 0)
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # noqa: BLE001 - shutting down: report, keep going
                    print(f"{name}: error while closing: {exc!r}", file=sys.stderr)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


class ResetClients:
    """The per-slot ``reset`` services (std_srvs/Trigger) of the simulator, as the replay node
    calls them: at most one request per slot in flight; :meth:`cancel` drops a request, and the
    answer of a dropped one is never delivered. ``on_answer(slot, ok, message)``."""

    def __init__(self, node: Node, prefix: str, slots, on_answer: Callable[[int, bool, str], None]):
        from std_srvs.srv import Trigger

        from ppod_ros.ros.topics import slot_topic

        self._request = Trigger.Request
        self.clients = {k: node.create_client(Trigger, slot_topic(prefix, k, "reset")) for k in slots}
        self.futures: dict[int, Any] = {}
        self.on_answer = on_answer

    def request(self, slot: int) -> bool:
        """False (nothing sent) while the service is not there."""
        cli = self.clients[slot]
        if not cli.service_is_ready():
            return False
        fut = self.futures[slot] = cli.call_async(self._request())
        fut.add_done_callback(lambda f, k=slot: self._done(k, f))
        return True

    def cancel(self, slot: int) -> None:
        fut = self.futures.pop(slot, None)
        if fut is not None:
            self.clients[slot].remove_pending_request(fut)

    def _done(self, slot: int, fut) -> None:
        if self.futures.get(slot) is not fut:
            return  # the answer of a request cancelled meanwhile
        del self.futures[slot]
        try:
            r = fut.result()
        except Exception as exc:  # noqa: BLE001 - a failed call is retried like a refused one
            self.on_answer(slot, False, f"reset failed: {exc!r}")
            return
        # outside the try: an error in handling the answer is the session's, not a failed call
        self.on_answer(slot, bool(r.success), str(r.message))
