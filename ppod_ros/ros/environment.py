"""The ROS 2 environment every process of the project runs with.

DDS discovery must stay on this machine (DESIGN.md §7): unless the user has set
``ROS_AUTOMATIC_DISCOVERY_RANGE`` themselves, everything the project starts runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``. An *empty* value counts as unset (rcl would read it as
the default range, which sends multicast out of the network interface).

* :func:`apply_ros_defaults` is called by every node entry point and tool before ``rclpy.init``
  (rcl reads the variables at init, from the process environment).
* :func:`ros_environment` builds the environment for child processes (the launcher, tests): the
  full parent environment (the ROS wheels re-exec Python with ``LD_LIBRARY_PATH``; children
  without it fail with ``ImportError: librcl_action.so``) plus the defaults.
* :func:`cleanup_shm` removes the ``/dev/shm/fastrtps_*`` files that killed processes leave
  behind, and only those no live process still holds.

Domain id: the user's ``ROS_DOMAIN_ID`` if set, else :data:`DEFAULT_DOMAIN_ID` (0, the ROS default,
so standard ROS tools on this machine see the stack without configuration).
"""

from __future__ import annotations

import os
from pathlib import Path

DISCOVERY_VAR = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DISCOVERY_DEFAULT = "LOCALHOST"
DOMAIN_VAR = "ROS_DOMAIN_ID"
DEFAULT_DOMAIN_ID = 0
MAX_DOMAIN_ID = 232  # rmw_fastrtps: domain ids 0..232 map to valid UDP ports

SHM_DIR = Path("/dev/shm")
SHM_PATTERNS = ("fastrtps_*", "sem.fastrtps_*")


def _check_domain_id(domain_id) -> int:
    try:
        d = int(domain_id)
    except (TypeError, ValueError):
        raise ValueError(f"ROS domain id must be an integer, got {domain_id!r}") from None
    if not 0 <= d <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS domain id must be in 0..{MAX_DOMAIN_ID}, got {d}")
    return d


def ros_environment(base: dict | None = None, domain_id: int | None = None) -> dict:
    """A copy of ``base`` (default ``os.environ``) with the project's ROS defaults.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` becomes ``LOCALHOST`` unless ``base`` sets it to a non-empty
    value. ``domain_id`` (if given) overrides ``ROS_DOMAIN_ID``.
    """
    env = dict(os.environ if base is None else base)
    if not env.get(DISCOVERY_VAR):
        env[DISCOVERY_VAR] = DISCOVERY_DEFAULT
    if domain_id is not None:
        env[DOMAIN_VAR] = str(_check_domain_id(domain_id))
    return env


def apply_ros_defaults(domain_id: int | None = None) -> None:
    """Set the project's defaults in this process's environment (before ``rclpy.init``).

    The discovery range is only set where the user has not set it; ``domain_id`` (an explicit
    command-line choice) overrides ``ROS_DOMAIN_ID``.
    """
    if not os.environ.get(DISCOVERY_VAR):
        os.environ[DISCOVERY_VAR] = DISCOVERY_DEFAULT
    if domain_id is not None:
        os.environ[DOMAIN_VAR] = str(_check_domain_id(domain_id))


def effective_domain_id(env: dict | None = None) -> int:
    """The domain id a process started with ``env`` joins."""
    env = os.environ if env is None else env
    raw = env.get(DOMAIN_VAR, "")
    return _check_domain_id(raw) if raw.strip() else DEFAULT_DOMAIN_ID


def shm_files() -> set[str]:
    """Names of the Fast DDS shared-memory files currently in ``/dev/shm``."""
    names: set[str] = set()
    for pat in SHM_PATTERNS:
        names.update(p.name for p in SHM_DIR.glob(pat))
    return names


def _shm_in_use() -> set[str]:
    """Names under /dev/shm that some live process has open or mapped."""
    used: set[str] = set()
    prefix = str(SHM_DIR) + "/"
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            for fd in (proc / "fd").iterdir():
                try:
                    target = os.readlink(fd)
                except OSError:
                    continue
                if target.startswith(prefix):
                    used.add(target[len(prefix):].removesuffix(" (deleted)"))
            with open(proc / "maps", "rb") as fh:
                for line in fh:
                    i = line.find(prefix.encode())
                    if i >= 0:
                        used.add(line[i + len(prefix):].decode(errors="replace").strip()
                                 .removesuffix(" (deleted)"))
        except OSError:  # process gone or not ours to read
            continue
    return used


def cleanup_shm(before: set[str] | None = None) -> list[str]:
    """Remove Fast DDS shm files no live process holds; returns the names removed.

    With ``before`` (a :func:`shm_files` snapshot) only files created since are considered, so
    other users' files are never touched.
    """
    candidates = shm_files()
    if before is not None:
        candidates -= set(before)
    if not candidates:
        return []
    used = _shm_in_use()
    removed = []
    for name in sorted(candidates - used):
        try:
            (SHM_DIR / name).unlink()
            removed.append(name)
        except OSError:
            pass
    return removed


# --- node runtime -----------------------------------------------------------------------------
#: Parameters of the ROS layer itself (group ``ros.*``), on top of :data:`ppod_ros.core.config.DEFAULTS`.
#: Every node declares all of them; each node reads the ones it uses (see docs/ros.md).
ROS_DEFAULTS: dict = {
    "slot_prefix": "env",
    "first_slot": 0,
    "num_slots": -1,
    "mode": "lockstep",
    "rate_hz": 10.0,
    "cmd_vel_timeout": 0.5,
    "preview_hz": 0.0,
    "resend_timeout": 2.0,
    "lost_timeout": 15.0,
    "slot_timeout": 60.0,
    "diagnostics_period": 1.0,
    "save_every_s": 120.0,
    "batch_wait": 0.002,
    "resume": False,
    "respawn": False,
    "respawn_delay": 1.0,
    "sim_processes": 1,
}

#: (who reads it, what it does) per ``ros.*`` parameter, for docs/ros.md
ROS_PARAM_DOCS: dict[str, tuple[str, str]] = {
    "slot_prefix": ("all nodes", "slot k lives in the namespace `<slot_prefix><k>` (relative to the node's namespace)"),
    "first_slot": ("sim_node", "first slot this process hosts"),
    "num_slots": ("sim_node", "how many slots it hosts; -1: `first_slot` .. `num_envs`-1"),
    "mode": ("sim_node", "`lockstep` (steps on the learner's `action`) or `realtime` (tele-op: steps at "
                         "`rate_hz` on the latest `cmd_vel`)"),
    "rate_hz": ("sim_node", "realtime mode: steps per second"),
    "cmd_vel_timeout": ("sim_node", "realtime mode: a `cmd_vel` older than this (s) counts as no command"),
    "preview_hz": ("sim_node", "rate of `camera/preview` (best effort, camera tasks only); 0: off"),
    "resend_timeout": ("sim_node, replay_node", "a source re-publishes a step not answered within this many "
                                                "seconds (lost messages, late subscribers; also the slot's "
                                                "heartbeat); 0: never"),
    "lost_timeout": ("replay_node", "a live slot with nothing heard (not even a re-sent step) for this many seconds has "
                                    "lost its source: the partial episode is dropped and the slot restarts"),
    "slot_timeout": ("replay_node", "a slot with no progress for this many seconds has lost its source "
                                    "(the partial episode is dropped); a silent one is lost after `lost_timeout`"),
    "diagnostics_period": ("all nodes", "seconds between `/diagnostics` messages; 0: none"),
    "save_every_s": ("replay_node", "save the replay store at least this often (background, also every "
                                    "`replay.save_every_episodes` live episodes, at most every 10 s); 0: "
                                    "only by episodes and at shutdown"),
    "batch_wait": ("learner_node", "wait up to this many seconds for the other slots' steps before "
                                   "answering a partial batch"),
    "resume": ("replay_node, learner_node", "continue from `run_dir` (replay store, checkpoint); the launcher "
                                            "sets it when it respawns them"),
    "respawn": ("launcher", "restart a node that dies (`ppod launch --respawn`)"),
    "respawn_delay": ("launcher", "seconds before a restart"),
    "sim_processes": ("launcher", "split the slots over this many `sim_node` processes"),
}

_BUILTIN_PARAMS = ("use_sim_time", "start_type_description_service")


def config_defaults() -> dict:
    """The nested defaults every node declares: the core config plus the ``ros`` group."""
    import copy

    from ppod_ros.core import config

    d = copy.deepcopy(config.DEFAULTS)
    ros = d.setdefault("ros", {})
    for k, v in ROS_DEFAULTS.items():
        ros.setdefault(k, copy.deepcopy(v))
    return d


def _coerce(default, value, name: str):
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        value = list(value)
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ValueError(f"parameter '{name}' must be a bool, got {value!r}")
    if isinstance(default, float):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"parameter '{name}' must be a number, got {value!r}") from None
    if isinstance(default, int):
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"parameter '{name}' must be an integer, got {value!r}") from None
        if not f.is_integer():
            raise ValueError(f"parameter '{name}' must be an integer, got {value!r}")
        return int(f)
    if isinstance(default, str):
        return str(value)
    if isinstance(default, list):
        if not isinstance(value, list):
            raise ValueError(f"parameter '{name}' must be a list, got {value!r}")
        if default and all(isinstance(x, float) for x in default):
            return [float(x) for x in value]
        return value
    return value


def declare_config(node) -> dict:
    """Declare every config default as a ROS parameter of ``node`` and return the nested config.

    ``node`` must be created with ``automatically_declare_parameters_from_overrides=True``: values
    from ``--params-file`` and ``-p name:=value`` then arrive as declared parameters (of whatever
    type the YAML gave them) and are coerced to the default's type here. ``env_kwargs`` is a mapping:
    it comes from the ``env_kwargs.*`` parameters (a nested mapping in a params file) or from a YAML
    string ``-p env_kwargs:="{max_steps: 50}"``. Unknown parameters are an error (typos must not
    pass silently).
    """
    import yaml
    from rclpy.parameter import Parameter

    from ppod_ros.core import config

    defaults = config_defaults()
    flat = config.flatten(defaults)
    values: dict = {}
    for name, default in flat.items():
        if name == "env_kwargs":
            continue
        if node.has_parameter(name):
            values[name] = _coerce(default, node.get_parameter(name).value, name)
        elif isinstance(default, list) and not default:
            values[name] = []
        else:
            node.declare_parameter(name, default)
            values[name] = default
    env_kwargs = dict(defaults.get("env_kwargs") or {})
    known = set(flat)
    unknown = []
    for name, param in list(node._parameters.items()):  # noqa: SLF001 - rclpy has no public listing
        if name in known or name in _BUILTIN_PARAMS or name.startswith("qos_overrides."):
            if name == "env_kwargs":
                v = param.value
                if param.type_ == Parameter.Type.STRING:
                    v = yaml.safe_load(v) if v.strip() else {}
                if not isinstance(v, dict):
                    raise ValueError(f"parameter 'env_kwargs' must be a mapping, got {v!r}")
                env_kwargs.update(v)
            continue
        if name.startswith("env_kwargs."):
            v = param.value
            env_kwargs[name[len("env_kwargs."):]] = list(v) if type(v).__name__ == "array" else v
            continue
        unknown.append(name)
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(sorted(unknown))} "
                         f"(see docs/ros.md for the parameter list)")
    cfg = config.unflatten(values)
    cfg["env_kwargs"] = env_kwargs
    config.validate(cfg)
    if not cfg.get("task"):
        cfg["task"] = cfg["env_id"]
    return cfg


def shutdown_logger(node):
    """A logger for messages during shutdown (after SIGINT the context is gone and the node's own
    logger cannot publish to /rosout any more)."""
    import rclpy

    if rclpy.ok(context=node.context):
        return node.get_logger()
    return rclpy.logging.get_logger(f"{node.get_name()}.shutdown")


def parameters_markdown() -> str:
    """The parameter tables of docs/ros.md: the ``ros.*`` group, then every config parameter."""
    import json

    from ppod_ros.core import config

    def fmt(v):
        return f"`{json.dumps(v)}`" if not isinstance(v, str) else (f"`'{v}'`" if v else "`''`")

    lines = ["| parameter | default | read by | meaning |", "|---|---|---|---|"]
    for k, v in ROS_DEFAULTS.items():
        who, what = ROS_PARAM_DOCS.get(k, ("", ""))
        lines.append(f"| `ros.{k}` | {fmt(v)} | {who} | {what} |")
    lines += ["", "Every key of the core configuration is a parameter of every node too (same names, "
              "dotted groups), so `-p ppo.clip:=0.1` and `--params-file` work as for any ROS node:", "",
              "| parameter | default |", "|---|---|"]
    for k, v in config.flatten(config.DEFAULTS).items():
        if k.startswith("ros."):
            continue
        lines.append(f"| `{k}` | {fmt(v)} |")
    return "\n".join(lines)


class LogOnce:
    """Logs the first problem of each kind with what was wrong, counts the rest."""

    def __init__(self, logger):
        self.logger = logger
        self.counts: dict[str, int] = {}

    def __call__(self, kind: str, detail: str) -> None:
        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        if n == 1:
            self.logger.warning(f"dropped ({kind}): {detail} (further '{kind}' drops are counted, "
                                f"not logged; see /diagnostics)")

    def total(self) -> int:
        return sum(self.counts.values())


def make_env(cfg: dict):
    """``gymnasium.make`` of the configured env (project ids registered first)."""
    import gymnasium as gym

    import ppod_ros.envs  # noqa: F401  (registers the project's env ids)

    return gym.make(cfg["env_id"], **(cfg.get("env_kwargs") or {}))


def env_spaces(cfg: dict):
    """``(observation_space, action_space)`` of the configured env (made once and closed)."""
    env = make_env(cfg)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def diagnostic_status(name: str, message: str, values: dict, level: int = 0):
    """A ``diagnostic_msgs/DiagnosticStatus`` with ``values`` as key/value strings."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    st = DiagnosticStatus()
    st.level = bytes([level])
    st.name = name
    st.message = message
    st.hardware_id = "ppod_ros"
    kvs = []
    for k, v in values.items():
        if isinstance(v, float):
            text = f"{v:.6g}"
        else:
            text = str(v)
        kvs.append(KeyValue(key=str(k), value=text))
    st.values = kvs
    return st


def run_node(factory, args=None, name: str = "node") -> int:
    """Entry-point body shared by the three nodes.

    Applies the ROS defaults, initialises rclpy with ``args`` (default ``sys.argv``: ``--ros-args``
    remapping and parameters), builds the node with ``factory()``, then calls ``node.run(executor)``
    on a single-threaded executor (:func:`make_executor`) until it returns or the process gets SIGINT/SIGTERM, and shuts down
    in the right order (``node.close()``, ``executor.shutdown()``, ``destroy_node``,
    ``rclpy.shutdown``). Returns the exit code (``node.exit_code``, 2 for a configuration error).
    """
    import sys

    apply_ros_defaults()
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=sys.argv if args is None else args)
    node = None
    executor = make_executor()
    code = 0
    try:
        try:
            node = factory()
        except (ValueError, TypeError, OSError) as exc:
            import logging

            msg = f"{name}: cannot start: {exc}"
            try:
                rclpy.logging.get_logger(name).fatal(msg)
            except Exception:  # noqa: BLE001
                logging.getLogger(name).error(msg)
            return 2
        executor.add_node(node)
        try:
            node.run(executor)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            # rclpy can raise from a take that races with the shutdown of the context by SIGINT
            if rclpy.ok(context=node.context):
                raise
        code = int(getattr(node, "exit_code", 0) or 0)
    finally:
        if node is not None:
            try:
                node.close()
            except Exception as exc:  # noqa: BLE001 - shutting down: report, keep going
                print(f"{name}: error while closing: {exc!r}", file=sys.stderr)
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


# --- a lean single-threaded executor ------------------------------------------------------------
def make_executor(context=None):
    """The executor the nodes spin: :class:`LeanExecutor`, or rclpy's SingleThreadedExecutor with
    ``PPOD_ROS_EXECUTOR=rclpy`` (for comparison and as a fallback)."""
    if os.environ.get("PPOD_ROS_EXECUTOR", "").lower() == "rclpy":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    return LeanExecutor(context=context)


def _lean_executor_class():
    from rclpy.executors import Executor, ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.subscription import Subscription
    from rclpy.timer import Timer

    class _LeanExecutor(Executor):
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

        def __init__(self, *, context=None):
            super().__init__(context=context)
            self._sig = None
            self._lists = None
            self._extra = None
            self._ws = None
            self._ws_key = None
            self._timeout_timer = None
            self._timeout_ns = None

        @staticmethod
        def _signature(nodes):
            # the node's own lists (its public properties are generators); a change in any count
            # rebuilds the entity lists
            return tuple((id(n), len(n._subscriptions), len(n._timers), len(n._clients),  # noqa: SLF001
                          len(n._services), len(n._guards), sum(1 for _ in n.waitables))  # noqa: SLF001
                         for n in nodes)

        def _collect(self):
            """Entity lists, their handles and pointer -> entity maps; rebuilt only when a node
            gains or loses an entity."""
            nodes = self.get_nodes()
            sig = self._signature(nodes)
            if sig != self._sig:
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
                    "sub": [x.handle for x in subs], "timer": [x.handle for x in timers],
                    "client": [x.handle for x in clients], "service": [x.handle for x in services],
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
                    self._context.handle)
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
                    if sub._callback_type is Subscription.CallbackType.MessageOnly:  # noqa: SLF001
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

    return _LeanExecutor


def LeanExecutor(context=None):  # noqa: N802 - a factory that reads like the class
    """See :func:`_lean_executor_class` (built lazily: rclpy is imported on first use)."""
    global _LEAN
    if _LEAN is None:
        _LEAN = _lean_executor_class()
    return _LEAN(context=context)


_LEAN = None
