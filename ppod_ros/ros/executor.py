"""The executor every node spins, chosen in one place: :func:`make_executor`.

:class:`LeanExecutor` is a single-threaded executor for nodes whose entities do not change while
they spin. It is kept because it measurably beats rclpy's SingleThreadedExecutor on the lockstep hot
path (docs/ros.md, "Executor": ``bench/ros_overhead.py`` ping-pong, measured side by side).
``PPOD_ROS_EXECUTOR=rclpy`` selects rclpy's SingleThreadedExecutor for comparison.

It reads the nodes' entities through their public properties (re-checked every ``RECHECK_S``
seconds, since the nodes create all of theirs at start) and, as any rclpy executor subclass,
the base class's protected state (task list, guard conditions, shutdown flag).
"""

from __future__ import annotations

import inspect
import os
import time

from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.timer import Timer

EXECUTORS = ("lean", "rclpy")  # what PPOD_ROS_EXECUTOR may choose for the nodes
LOOP_EXECUTORS = ("rclpy", "events")  # for a loop of bounded spin_once calls whose entities change (ppod view)


def make_executor(context: Context | None = None, kind: str | None = None) -> Executor:
    """The executor the nodes spin (``PPOD_ROS_EXECUTOR``: lean (default) or rclpy), or ``kind``.

    ``kind`` may also be ``events``: rclpy's experimental ``EventsExecutor``. It is not offered to
    the nodes (a node spinning it with ``rclpy.spin`` did not stop on SIGINT, docs/ros.md), only
    to loops that call ``spin_once`` with a timeout and so return to Python between events. (A
    :class:`LeanExecutor` keeps its entities' handles between re-checks: a node that destroys
    subscriptions while it spins, as ``ppod view`` does, needs ``rclpy`` or ``events``.)"""
    if kind is None:
        kind = os.environ.get("PPOD_ROS_EXECUTOR", "lean").lower() or "lean"
        if kind not in EXECUTORS:
            raise ValueError(f"PPOD_ROS_EXECUTOR must be one of {', '.join(EXECUTORS)} (got '{kind}')")
    if kind == "rclpy":
        return SingleThreadedExecutor(context=context)
    if kind == "lean":
        return LeanExecutor(context=context)
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    raise ValueError(f"executor must be one of lean, {', '.join(LOOP_EXECUTORS)} (got '{kind}')")


class LeanExecutor(Executor):
    """Single-threaded executor for nodes whose entities do not change while they spin.

    rclpy's SingleThreadedExecutor rebuilds its wait set from every entity (with a context
    manager per handle) before each wait, wraps every callback in a coroutine task and wakes
    itself up once more after each callback: with the per-slot topics of 8 env slots that was
    40% of the CPU time of the sim and replay nodes. This one keeps the entity lists (rebuilt
    only when a node gains or loses an entity), waits once, then runs every ready callback
    in the calling thread.

    Same semantics otherwise: timers, subscriptions, services, clients (futures complete in
    place, their done callbacks run at once), guard conditions, waitables (QoS events), tasks
    created with :meth:`create_task`; SIGINT and context shutdown wake it up.
    """

    def __init__(self, *, context: Context | None = None):
        super().__init__(context=context)
        self._sig = None
        self._lists = None
        self._extra = None
        self._ws = None
        self._ws_key = None
        self._timeout_timer = None
        self._timeout_ns = None
        self._checked = 0.0
        self._n_nodes = 0
        self._message_only: dict[int, bool] = {}

    #: seconds between checks for entities added to or removed from the nodes
    RECHECK_S = 0.5

    @staticmethod
    def _signature(nodes):
        # entity counts per node, through the nodes' public (generator) properties; a change
        # rebuilds the entity lists
        return tuple(
            (
                id(n),
                *(
                    sum(1 for _ in group)
                    for group in (n.subscriptions, n.timers, n.clients, n.services, n.guards, n.waitables)
                ),
            )
            for n in nodes
        )

    def _collect(self):
        """Entity lists, their handles and pointer -> entity maps; rebuilt only when a node
        gains or loses an entity."""
        nodes = self.get_nodes()
        now = time.monotonic()
        if self._lists is not None and now - self._checked < self.RECHECK_S and len(nodes) == self._n_nodes:
            return self._lists
        self._checked, self._n_nodes = now, len(nodes)
        sig = self._signature(nodes)
        if sig != self._sig:
            self._message_only.clear()
            subs, timers, clients, services, guards, waitables = [], [], [], [], [], []
            for n in nodes:
                subs.extend(n.subscriptions)
                timers.extend(n.timers)
                clients.extend(n.clients)
                services.extend(n.services)
                guards.extend(n.guards)
                waitables.extend(n.waitables)
            extra = None
            for w in waitables:
                e = w.get_num_entities()
                extra = e if extra is None else extra + e
            handles = {
                "sub": [x.handle for x in subs],
                "timer": [x.handle for x in timers],
                "client": [x.handle for x in clients],
                "service": [x.handle for x in services],
                "guard": [x.handle for x in guards],
            }
            self._maps = {
                "subscription": {h.pointer: x for h, x in zip(handles["sub"], subs)},
                "timer": {h.pointer: x for h, x in zip(handles["timer"], timers)},
                "client": {h.pointer: x for h, x in zip(handles["client"], clients)},
                "service": {h.pointer: x for h, x in zip(handles["service"], services)},
                "guard_condition": {h.pointer: x for h, x in zip(handles["guard"], guards)},
            }
            self._order = {kind: {p: i for i, p in enumerate(m)} for kind, m in self._maps.items()}
            self._lists = (subs, timers, clients, services, guards, waitables)
            self._handles = handles
            self._extra = extra
            self._sig = sig
            self._ws = None
            self._ws_key = None
        return self._lists

    def _takes_message_only(self, sub) -> bool:
        """Whether the callback is called with the message alone, rclpy's rule: if it can be
        called with one argument (else with the message and its info); decided once per
        subscription."""
        known = self._message_only.get(id(sub))
        if known is None:
            try:
                inspect.signature(sub.callback).bind(object())
                known = True
            except TypeError:
                known = False
            self._message_only[id(sub)] = known
        return known

    def _ready(self, ws, kind: str) -> list:
        """The ready entities of ``kind`` in creation order (as rclpy runs them)."""
        m, order = self._maps[kind], self._order[kind]
        ptrs = [p for p in ws.get_ready_entities(kind) if p in m]
        if len(ptrs) > 1:
            ptrs.sort(key=order.__getitem__)
        return [m[p] for p in ptrs]

    def spin_once(self, timeout_sec=None) -> None:
        if self._is_shutdown:
            return
        if self._tasks:
            with self._tasks_lock:
                tasks = [t for t, _e, _n in self._tasks if not t.done()]
            for task in tasks:  # tasks from create_task (e.g. done callbacks of futures)
                if not task.executing():
                    task()
            with self._tasks_lock:
                self._tasks = [(t, e, n) for t, e, n in self._tasks if not t.done()]
        subs, timers, clients, services, guards, waitables = self._collect()
        h = self._handles
        timeout_ns = -1 if timeout_sec is None else max(0, int(timeout_sec * 1e9))
        timeout_timer = None
        if timeout_ns > 0:
            if self._timeout_ns != timeout_ns:
                if self._timeout_timer is not None:
                    self._timeout_timer.destroy()
                self._timeout_timer = Timer(None, None, timeout_ns, self._clock, context=self._context)
                self._timeout_ns = timeout_ns
            else:
                self._timeout_timer.reset()
            timeout_timer = self._timeout_timer
        own_guards = [g.handle for g in (self._guard, self._sigint_gc) if g is not None]
        key = (timeout_timer is not None, len(own_guards))
        if self._ws is None or self._ws_key != key:
            extra = self._extra
            self._ws = _rclpy.WaitSet(
                len(subs) + (extra.num_subscriptions if extra else 0),
                len(guards) + len(own_guards) + (extra.num_guard_conditions if extra else 0),
                len(timers) + (timeout_timer is not None) + (extra.num_timers if extra else 0),
                len(clients) + (extra.num_clients if extra else 0),
                len(services) + (extra.num_services if extra else 0),
                extra.num_events if extra else 0,
                self._context.handle,
            )
            self._ws_key = key
        ws = self._ws
        ws.clear_entities()
        for x in h["sub"]:
            ws.add_subscription(x)
        for x in h["client"]:
            ws.add_client(x)
        for x in h["service"]:
            ws.add_service(x)
        for x in h["timer"]:
            ws.add_timer(x)
        if timeout_timer is not None:
            ws.add_timer(timeout_timer.handle)
        for x in h["guard"]:
            ws.add_guard_condition(x)
        for x in own_guards:
            ws.add_guard_condition(x)
        for w in waitables:
            w.add_to_wait_set(ws)
        ws.wait(timeout_ns)
        if self._is_shutdown:
            return
        if not self._context.ok():
            raise ExternalShutdownException()

        ready_timers = self._ready(ws, "timer")
        ready_subs = self._ready(ws, "subscription")
        ready_guards = self._ready(ws, "guard_condition")
        ready_clients = self._ready(ws, "client")
        ready_services = self._ready(ws, "service")
        ready_waitables = [w for w in waitables if w.is_ready(ws)] if waitables else ()

        for t in ready_timers:
            if t.handle.is_timer_ready():
                t.handle.call_timer()
                t.callback()
        for sub in ready_subs:
            # one message per wait, as rclpy does: a subscription with more queued stays
            # ready and the next wait returns at once (a take that finds nothing costs
            # as much as one that finds a message)
            info = sub.handle.take_message(sub.msg_type, sub.raw)
            if info is not None:
                if self._takes_message_only(sub):
                    sub.callback(info[0])
                else:
                    sub.callback(*info)
        for g in ready_guards:
            if g.callback is not None:
                g.callback()
        for c in ready_clients:
            header, response = c.handle.take_response(c.srv_type.Response)
            if header is not None:
                try:
                    fut = c.get_pending_request(header.request_id.sequence_number)
                except KeyError:
                    pass  # cancelled
                else:
                    fut.set_result(response)
        for srv in ready_services:
            request, header = srv.handle.service_take_request(srv.srv_type.Request)
            if header is not None:
                response = srv.callback(request, srv.srv_type.Response())
                srv.send_response(response, header)
        for w in ready_waitables:
            data = w.take_data()
            coro = w.execute(data)
            try:
                coro.send(None)
            except StopIteration:
                pass

    def shutdown(self, timeout_sec=None) -> bool:
        if self._timeout_timer is not None:
            try:
                self._timeout_timer.destroy()
            except Exception:  # noqa: BLE001
                pass
            self._timeout_timer = None
        return super().shutdown(timeout_sec)
