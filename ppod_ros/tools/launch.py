"""``ppod launch CONFIG``: the whole ROS 2 stack, one process per node (ros2 launch is not
available from the wheels).

* Reads CONFIG like ``ppod train`` does (``load_config``: defaults, ``/**``, the node sections,
  then ``--set`` overrides) and writes the merged result to ``run_dir/launch_params.yaml`` as a
  ``/**`` parameter file, so that all nodes see the same values (a node section in CONFIG
  applies to the whole stack here, as in the in-process trainer).
* Starts ``replay_node``, ``sim_node`` (``ros.sim_processes`` of them, splitting the slots; named
  ``sim_node_0`` ... when more than one) and ``learner_node``, each as ``python -m <node>.node
  --ros-args --params-file run_dir/launch_params.yaml -r __node:=<name>``, with the full parent
  environment (the ROS wheels need ``LD_LIBRARY_PATH``) plus ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
  unless the user set it, and ``ROS_DOMAIN_ID`` = ``--domain-id``, else the user's
  ``ROS_DOMAIN_ID``, else :data:`ppod_ros.ros.environment.DEFAULT_DOMAIN_ID`.
* Prefixes every output line of a node with its name (coloured on a terminal) and keeps a copy in
  ``run_dir/logs/<name>.log``.
* Ctrl-C / SIGTERM stops every node: SIGINT, then SIGTERM after ``--grace`` seconds, then SIGKILL.
  Children die with the launcher even if it is killed (``PR_SET_PDEATHSIG``).
* A node that dies is reported with its exit code; exit code 2 (a configuration error) stops the
  stack; otherwise, with ``--respawn`` (or ``ros.respawn: true``) it is restarted after
  ``ros.respawn_delay`` s (replay_node and learner_node with ``ros.resume:=true``, so they
  continue from ``run_dir``; a sim_node with ``ros.restarts:=N``, so its episodes begin from new
  start positions, not the first ones again); without, the stack is stopped and the launcher
  exits with code 1.
* A stack resumed by hand (``ros.resume``) gives its sims ``ros.sitting`` = the learner's updates
  in ``run_dir/checkpoint.pt`` (:func:`resumed_sitting`) unless the config sets it.
* When ``learner_node`` exits with code 0 (frame budget reached) the other nodes are stopped and the
  launcher exits with 0. A learner stopped before its budget by a signal not from the launcher
  (``kill``, SIGTERM from a supervisor) exits with 130 and is handled like a node that died
  (respawned with ``--respawn``, else the stack stops and the launcher exits with 1).

Across machines (docs/multihost.md) every machine runs ``ppod launch`` with the same config and
its part of the stack:

* ``--nodes sim,replay,learner,discovery`` (any subset; default the first three): ``discovery``
  is a Fast DDS Discovery Server (``fast-discovery-server`` from the venv) at ``--discovery-server``;
* ``--slots A-B``: the slots this machine's sims serve (split over ``ros.sim_processes`` processes,
  named ``sim_node_<first>_<last>`` so that names stay unique across machines);
* ``--discovery local|subnet|server`` (default ``local``: LOCALHOST, and an environment that
  would widen discovery is refused); ``--peers`` (subnet) and ``--discovery-server`` (server).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ppod_ros.core.config import Config, write_params_file
from ppod_ros.core.sessions.learner_run import STOPPED_EARLY
from ppod_ros.core.sessions.peers import format_slots, parse_slots
from ppod_ros.ros.environment import (
    DEFAULT_DOMAIN_ID,
    DISCOVERY_MODES,
    SERVER_VAR,
    describe_discovery,
    discovery_environment,
    effective_domain_id,
    library_path,
    ros_environment,
)

COLOURS = ("\033[36m", "\033[33m", "\033[35m", "\033[32m", "\033[34m", "\033[31m")
RESET = "\033[0m"
MAX_RESPAWNS = 20  # per node; a node that keeps dying stops the stack
ROLES = ("sim", "replay", "learner", "discovery")
DEFAULT_ROLES = ("sim", "replay", "learner")


def _die_with_parent() -> Callable[[], None] | None:
    """The ``preexec_fn`` that gives a child SIGTERM when the launcher dies (``PR_SET_PDEATHSIG``),
    or None where there is no ``prctl``. libc is loaded here, in the launcher: the function that
    runs in the child, between fork and exec while the launcher's reader threads are alive, only
    makes the one call, imports nothing and loads nothing. A launcher that died before the call
    is caught by the parent's pid."""
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: best effort
        return None
    parent = os.getpid()

    def in_child() -> None:
        prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the launcher is already gone: no node starts
            os._exit(143)  # not a SIGTERM to itself: the launcher's own handler is still installed here

    return in_child


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name} (exit code {code})"
        except ValueError:
            return f"killed by signal {-code}"
    if code == STOPPED_EARLY:
        return f"stopped by a signal before its end, exit code {code}"
    return f"exit code {code}"


@dataclass
class NodeSpec:
    name: str
    module: str  # 'sim_node.node'
    extra: list[str] = field(default_factory=list)  # more --ros-args
    resume_on_respawn: bool = False
    reseed_on_respawn: bool = False  # a sim_node: its restarts count goes with it (new start positions)
    argv: list[str] | None = None  # a program that is not a node (the discovery server): run as is
    env: dict[str, str] = field(default_factory=dict)  # added to the stack's environment


class _Child:
    def __init__(self, spec: NodeSpec, colour: str):
        self.spec = spec
        self.colour = colour
        self.proc: subprocess.Popen | None = None
        self.reader: threading.Thread | None = None
        self.respawns = 0
        self.restart_at: float | None = None
        self.finished = False  # exited and will not be restarted


class Launcher:
    def __init__(
        self,
        specs: list[NodeSpec],
        params_file: Path,
        env: dict,
        log_dir: Path | None,
        respawn: bool = False,
        respawn_delay: float = 1.0,
        grace: float = 10.0,
        colour: bool | None = None,
        out=None,
        python: str | None = None,
        serves_only: bool = False,
    ):
        self.params_file = Path(params_file)
        self.serves_only = serves_only  # ros.train false: a learner's 0 is a stop, there is no budget
        self.env = env
        self.log_dir = log_dir
        self.respawn = respawn
        self.respawn_delay = respawn_delay
        self.grace = grace
        self.out = out or sys.stdout
        self.colour = self.out.isatty() if colour is None else colour
        self.python = python or sys.executable
        self.children = [_Child(s, COLOURS[i % len(COLOURS)]) for i, s in enumerate(specs)]
        self._lock = threading.Lock()
        self._out_gone = False
        self._stop = threading.Event()
        self._in_child = _die_with_parent()  # made here, in the thread that starts the children
        self.width = max(len(s.name) for s in specs)

    # -- output -----------------------------------------------------------------------------
    def say(self, text: str, name: str = "launch", colour: str = "\033[1m") -> None:
        """One line on the terminal. A terminal that went away (``| tee`` or ``| head`` closed, a
        dropped ssh session) is given up, not fatal: the stack still stops in order, the children's
        output still drains into their logs."""
        tag = f"[{name}]".ljust(self.width + 2)
        with self._lock:
            if self._out_gone:
                return
            try:
                if self.colour:
                    self.out.write(f"{colour}{tag}{RESET} {text}\n")
                else:
                    self.out.write(f"{tag} {text}\n")
                self.out.flush()
            except (OSError, ValueError):  # BrokenPipeError, EIO, a closed file
                self._out_gone = True
                if self.out is sys.stdout:  # else the exit's flush of stdout fails again (exit code 120)
                    try:
                        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                    except (OSError, ValueError):
                        pass

    def _pump(self, child: _Child, proc: subprocess.Popen) -> None:
        log = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = open(self.log_dir / f"{child.spec.name}.log", "a", buffering=1)
        try:
            for raw in iter(proc.stdout.readline, b""):
                line = raw.decode(errors="replace").rstrip("\n")
                if log is not None:
                    log.write(line + "\n")
                self.say(line, child.spec.name, child.colour)
        finally:
            if log is not None:
                log.close()

    # -- processes --------------------------------------------------------------------------
    def command(self, child: _Child) -> list[str]:
        s = child.spec
        if s.argv is not None:
            return list(s.argv)
        cmd = [
            self.python,
            "-m",
            s.module,
            "--ros-args",
            "--params-file",
            str(self.params_file),
            "-r",
            f"__node:={s.name}",
            *s.extra,
        ]
        if child.respawns and s.resume_on_respawn:
            cmd += ["-p", "ros.resume:=true"]
        if child.respawns and s.reseed_on_respawn:
            cmd += ["-p", f"ros.restarts:={child.respawns}"]
        return cmd

    def start(self, child: _Child) -> None:
        env = dict(self.env)
        env.update(child.spec.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        if self.colour:
            env.setdefault("RCUTILS_COLORIZED_OUTPUT", "1")
        child.proc = subprocess.Popen(
            self.command(child),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=self._in_child,
        )
        child.restart_at = None
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()
        self.say(f"started {child.spec.name} (pid {child.proc.pid})")

    def _signal(self, proc: subprocess.Popen, sig: int) -> None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        except PermissionError:
            proc.send_signal(sig)

    def stop_all(self) -> None:
        live = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for sig, wait in ((signal.SIGINT, self.grace), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            live = [c for c in live if c.proc.poll() is None]
            if not live:
                break
            if sig != signal.SIGINT:
                self.say(f"{', '.join(c.spec.name for c in live)} still running: sending {signal.Signals(sig).name}")
            for c in live:
                self._signal(c.proc, sig)
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in live):
                time.sleep(0.05)
        for c in self.children:
            if c.proc is not None:
                if c.proc.poll() is not None:
                    # clean up what a killed child left in its process group
                    self._signal(c.proc, signal.SIGKILL)
                if c.reader is not None:
                    c.reader.join(timeout=2.0)
                code = c.proc.poll()
                if code is not None and not c.finished:
                    self.say(f"{c.spec.name} stopped ({_describe_exit(code)})")

    def request_stop(self, *_args) -> None:
        self._stop.set()

    def run(self, install_signals: bool = True) -> int:
        if install_signals:
            old = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            for c in self.children:
                self.start(c)
            return self._monitor()
        finally:
            self.stop_all()
            if install_signals:
                for s, h in old.items():
                    signal.signal(s, h)

    def _monitor(self) -> int:
        while not self._stop.is_set():
            now = time.monotonic()
            for c in self.children:
                if c.finished:
                    continue
                if c.proc is None or c.restart_at is not None:
                    if c.restart_at is not None and now >= c.restart_at:
                        self.start(c)
                    continue
                code = c.proc.poll()
                if code is None:
                    continue
                if c.reader is not None:
                    c.reader.join(timeout=2.0)
                if c.spec.name.startswith("learner") and code == 0:
                    c.finished = True
                    why = "stopped; it only served its policy" if self.serves_only else "frame budget reached"
                    self.say(f"{c.spec.name} finished ({why}): stopping the stack")
                    return 0
                self.say(f"{c.spec.name} {'stopped' if code == STOPPED_EARLY else 'died'} ({_describe_exit(code)})")
                if code == 2:
                    c.finished = True
                    self.say(f"{c.spec.name} could not start (configuration error, see its output): stopping the stack")
                    return 1
                if self.respawn and c.respawns < MAX_RESPAWNS:
                    c.respawns += 1
                    c.restart_at = now + self.respawn_delay
                    self.say(
                        f"respawning {c.spec.name} in {self.respawn_delay:g} s (respawn {c.respawns}/{MAX_RESPAWNS})"
                    )
                    continue
                c.finished = True
                self.say(f"{c.spec.name} is not respawned: stopping the stack")
                return 1
            self._stop.wait(0.1)
        self.say("stop requested: stopping the stack")
        return 0


# --- config -> parameter file -------------------------------------------------------------------
def parse_roles(text: str) -> tuple[str, ...]:
    """``'replay,learner'`` -> ``('replay', 'learner')``, in the order they start; ``ValueError`` if unknown."""
    roles = [r.strip().removesuffix("_node") for r in text.split(",") if r.strip()]
    bad = [r for r in roles if r not in ROLES]
    if bad or not roles:
        raise ValueError(f"--nodes takes a comma-separated subset of {','.join(ROLES)}, got {text!r}")
    return tuple(r for r in ("discovery", "replay", "sim", "learner") if r in roles)


def _split(slots: list[int], k: int) -> list[list[int]]:
    k = max(1, min(k, len(slots)))
    out, first = [], 0
    for i in range(k):
        size = len(slots) // k + (1 if i < len(slots) % k else 0)
        out.append(slots[first : first + size])
        first += size
    return out


def node_specs(
    cfg: Config,
    roles: tuple[str, ...] = DEFAULT_ROLES,
    slots: list[int] | None = None,
    server: str | None = None,
    python: str | None = None,
) -> list[NodeSpec]:
    """The processes of this machine's part of the stack.

    ``slots`` (``--slots``): the sims serve these (one contiguous range) and are named
    ``sim_node_<first>_<last>``; without it they serve every slot, as ``sim_node`` (or ``sim_node_<i>``
    with ``ros.sim_processes`` > 1). ``server`` (``HOST:PORT``) is the discovery server's address."""
    specs = []
    if "discovery" in roles:
        if not server:
            raise ValueError(
                "--nodes discovery runs the discovery server: use --discovery server --discovery-server HOST:PORT"
            )
        host, _, port = server.rpartition(":")
        exe = Path(python or sys.executable).parent / "fast-discovery-server"
        specs.append(
            NodeSpec(
                "discovery_server",
                "",
                argv=[str(exe), "-i", "0", "-l", host, "-p", port],
                env={"LD_LIBRARY_PATH": library_path(os.environ)},
            )
        )
    if "replay" in roles:
        specs.append(NodeSpec("replay_node", "replay_node.node", resume_on_respawn=True))
    if "sim" in roles:
        named = slots is not None
        slots = list(range(cfg.num_envs)) if slots is None else slots
        if slots != list(range(slots[0], slots[-1] + 1)):
            raise ValueError(f"--slots takes one range A-B, got {format_slots(slots)}")
        parts = _split(slots, cfg.ros.sim_processes)
        for i, part in enumerate(parts):
            if named:
                name = f"sim_node_{part[0]}_{part[-1]}"
            else:
                name = "sim_node" if len(parts) == 1 else f"sim_node_{i}"
            extra = [] if part == list(range(cfg.num_envs)) else ["-p", f"ros.first_slot:={part[0]}"]
            extra += [] if not extra else ["-p", f"ros.num_slots:={len(part)}"]
            specs.append(NodeSpec(name, "sim_node.node", extra, reseed_on_respawn=True))
    if "learner" in roles:
        specs.append(NodeSpec("learner_node", "learner_node.node", resume_on_respawn=True))
    return specs


def resumed_sitting(cfg: Config) -> int:
    """The ``ros.sitting`` this machine's sims start with: the one the config sets, else, for a stack
    resumed by hand (``ros.resume``), the learner's updates in ``run_dir/checkpoint.pt``, the number
    ``ppod train --resume`` reseeds its slots with, so that the slots begin from new start positions
    rather than replay the first sitting's. 0 (a fresh sim) when there is no checkpoint on this
    machine (a sim-only machine of a multi-host run: set ``ros.sitting`` there by hand)."""
    if not cfg.ros.resume or cfg.ros.sitting:
        return cfg.ros.sitting
    from ppod_ros.experiment import CHECKPOINT_NAME

    path = Path(cfg.run_dir) / CHECKPOINT_NAME
    if not path.is_file():
        return 0
    from ppod_ros.algo.checkpoint import saved_updates

    return saved_updates(path)


def main(argv: list[str] | None = None) -> int:
    from ppod_ros.core.config import add_override_arguments, overrides_from_args

    ap = argparse.ArgumentParser(
        prog="ppod launch",
        description="Start sim_node, replay_node and learner_node for a config file (like ros2 launch).",
    )
    ap.add_argument("config", help="config/*.yaml (ros__parameters file)")
    ap.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help=f"ROS_DOMAIN_ID for the stack (default: $ROS_DOMAIN_ID, else {DEFAULT_DOMAIN_ID})",
    )
    ap.add_argument("--respawn", action="store_true", help="restart nodes that die (ros.respawn)")
    ap.add_argument(
        "--nodes",
        default=",".join(DEFAULT_ROLES),
        help=f"this machine's part of the stack, a subset of {','.join(ROLES)} (default: {','.join(DEFAULT_ROLES)})",
    )
    ap.add_argument("--slots", default=None, metavar="A-B", help="the slots this machine's sims serve (default: all)")
    ap.add_argument(
        "--discovery",
        choices=DISCOVERY_MODES,
        default="local",
        help="local: this machine only (default); subnet: multicast + --peers; server: --discovery-server",
    )
    ap.add_argument(
        "--peers", default=None, metavar="HOST[,HOST]", help="--discovery subnet: unicast peers (ROS_STATIC_PEERS)"
    )
    ap.add_argument(
        "--discovery-server",
        default=None,
        metavar="HOST[:PORT]",
        help=f"--discovery server: the Fast DDS Discovery Server (default: ${SERVER_VAR})",
    )
    add_override_arguments(ap)
    ap.add_argument(
        "--grace", type=float, default=10.0, help="seconds between SIGINT and SIGTERM when stopping (default 10)"
    )
    ap.add_argument("--no-color", action="store_true", help="no colours in the output")
    again = ap.add_mutually_exclusive_group()
    again.add_argument(
        "--resume", action="store_true", help="continue the run in run_dir (ros.resume; the learner and replay node)"
    )
    again.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run run_dir holds (else a run_dir with a run is refused; a sim-only machine has none)",
    )
    args = ap.parse_args(argv)

    from ppod_ros.core.config import ConfigError, load_config

    overrides = overrides_from_args(args)
    if args.resume:
        overrides.append("ros.resume=true")
    try:
        cfg = load_config(args.config, overrides)
        roles = parse_roles(args.nodes)
        slots = parse_slots(args.slots, cfg.num_envs) if args.slots is not None else None
        if slots is not None and "sim" not in roles:
            raise ValueError("--slots says which slots this machine's sims serve: add sim to --nodes")
    except (ConfigError, ValueError) as exc:
        print(f"ppod launch: {exc}", file=sys.stderr)
        return 2
    try:
        env = ros_environment(domain_id=args.domain_id)
        domain = effective_domain_id(env)
        peers = [p.strip() for p in args.peers.split(",") if p.strip()] if args.peers else None
        env = discovery_environment(env, args.discovery, peers=peers, server=args.discovery_server)
        specs = node_specs(cfg, roles, slots, server=env.get(SERVER_VAR))
    except ValueError as exc:
        print(f"ppod launch: {exc}", file=sys.stderr)
        return 2
    if "replay" in roles or "learner" in roles:
        try:  # the env id, the demonstrations and their shape, before any node starts
            from ppod_ros.experiment import preflight

            preflight(cfg, log=lambda text: print(f"ppod launch: {text}", file=sys.stderr))
        except ConfigError as exc:
            print(f"ppod launch: {exc}", file=sys.stderr)
            return 2
    if "replay" in roles or "learner" in roles:  # the machine that trains: not over an earlier run unasked
        from ppod_ros.core.config import ConfigError
        from ppod_ros.experiment import claim_run_dir

        try:
            removed = claim_run_dir(cfg.run_dir, resume=cfg.ros.resume, overwrite=args.overwrite)
        except ConfigError as exc:
            print(f"ppod launch: {exc}", file=sys.stderr)
            return 2
        if removed:
            print(f"ppod launch: --overwrite: removed {', '.join(removed)} from {cfg.run_dir}", file=sys.stderr)
    if args.respawn:
        cfg = dataclasses.replace(cfg, ros=dataclasses.replace(cfg.ros, respawn=True))
    resumed = ""
    if "sim" in roles:
        try:
            sitting = resumed_sitting(cfg)
        except Exception as exc:  # an unreadable checkpoint: the learner says what is wrong with it
            why = f"ppod launch: cannot read the checkpoint's updates ({exc}); ros.sitting stays {cfg.ros.sitting}"
            print(why, file=sys.stderr)
            sitting = cfg.ros.sitting
        if sitting != cfg.ros.sitting:
            cfg = dataclasses.replace(cfg, ros=dataclasses.replace(cfg.ros, sitting=sitting))
            resumed = f"resumed at update {sitting}: the sims begin from new start positions (ros.sitting {sitting})"
    env["ROS_DOMAIN_ID"] = str(domain)
    run_dir = Path(cfg.run_dir)
    params = write_params_file(
        cfg, run_dir / "launch_params.yaml", "written by `ppod launch`: the merged config every node of this run loaded"
    )
    launcher = Launcher(
        specs,
        params,
        env,
        run_dir / "logs",
        respawn=cfg.ros.respawn,
        respawn_delay=cfg.ros.respawn_delay,
        grace=args.grace,
        colour=False if args.no_color else None,
        serves_only=not cfg.ros.train,
    )
    part = "" if set(roles) == set(DEFAULT_ROLES) and slots is None else f"; nodes {','.join(roles)}"
    if slots is not None:
        part += f", slots {format_slots(slots)}"
    launcher.say(
        f"{cfg.algo} on {cfg.env_id}, {cfg.num_envs} slots{part}; ROS_DOMAIN_ID={domain}, "
        f"{describe_discovery(env)}; run_dir {run_dir}; parameters {params}"
    )
    if resumed:
        launcher.say(resumed)
    if args.discovery != "local":
        launcher.say(f"discovery widened beyond this machine on purpose (--discovery {args.discovery})")
    return launcher.run()


if __name__ == "__main__":
    sys.exit(main())
