"""``ppod view``: one process, an rclpy node plus a web server, serving one page for a running stack.

The node (:mod:`ppod_ros.tools.view.node`) spins in the main thread, the web server
(:mod:`ppod_ros.tools.view.web`) in a second one; they meet in the model
(:mod:`ppod_ros.tools.view.model`). ``--foxglove`` also starts a foxglove-sdk WebSocket server
(:mod:`ppod_ros.tools.view.foxglove_bridge`). See docs/view.md.
"""

from __future__ import annotations

import argparse
import faulthandler
import ipaddress
import os
import signal
import sys
import threading
import time
from pathlib import Path

from ppod_ros.core.config import add_set_argument
from ppod_ros.tools.topic_tools import EXECUTORS

LOOPBACK_NAMES = {"localhost", "ip6-localhost"}


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_warning(host: str) -> str | None:
    """The warning printed when the page is served beyond this machine."""
    if is_loopback(host):
        return None
    return (
        f"ppod view: WARNING: serving on {host}: anyone who can reach this address on the network can "
        "watch the run and drive the robot (tele-op and capture have no login). Use the default "
        "--host 127.0.0.1 and an SSH tunnel unless the network is yours."
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ppod view",
        description=(
            "Watch a running ppod_ros stack in a browser: camera tiles per env slot, the source of "
            "each slot's episode (live / D_R / D_V, from replay_node's /diagnostics), the schedule "
            "and buffers, training curves, nodes and topics; drive a realtime sim_node slot with the "
            "keyboard and record demonstrations from the page. Works for a stack started by "
            "`ppod launch` or by hand (on the same ROS_DOMAIN_ID)."
        ),
        epilog=(
            "Live camera tiles come from `camera/preview`: start the sim_node with `ros.preview_hz` > 0 (e.g. "
            "`ppod launch CONFIG --set ros.preview_hz=10`). Tele-op and capture need a sim_node in "
            "`ros.mode: realtime`; capture also needs --config and --out. See docs/view.md."
        ),
    )
    p.add_argument("--config", help="the stack's config file: slot prefix and count, and what a capture needs")
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080; 0: any free port)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1, this machine only; anything else prints a warning)",
    )
    p.add_argument("--out", type=Path, default=None, help="capture: folder for the kept demonstrations")
    p.add_argument(
        "--camera",
        choices=("auto", "preview", "raw"),
        default="auto",
        help="tiles from <slot>/camera/preview while a slot plays live and a throttled <slot>/camera/image_raw "
        "while it replays (auto, the default), or from one of the two only",
    )
    p.add_argument("--fps", type=float, default=10.0, help="most frames per second per tile (default 10)")
    p.add_argument("--slot-prefix", default="env", help="slot namespaces <prefix><k> without --config (default env)")
    p.add_argument("--speed", type=float, default=1.0, help="tele-op: linear.x of a forward key")
    p.add_argument("--turn", type=float, default=1.0, help="tele-op: angular.z of a turn key")
    p.add_argument("--rate", type=float, default=10.0, help="tele-op: the held command is re-sent at this rate (Hz)")
    p.add_argument("--capture-timeout", type=float, default=30.0, help="capture: give up a wait after this (s)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="events",
        help="executor of the view's node: events (rclpy's experimental EventsExecutor, the default: "
        "a third of the CPU, docs/view.md) or rclpy (its SingleThreadedExecutor)",
    )
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="also serve a foxglove-sdk WebSocket for the Foxglove app (needs the `foxglove` extra)",
    )
    p.add_argument("--foxglove-port", type=int, default=8765, help="port of the Foxglove WebSocket (default 8765)")
    add_set_argument(p, "ros.slot_prefix=env", "a config parameter (with --config)")
    return p


#: seconds the view may take to stop after SIGINT or SIGTERM
STOP_GRACE_S = 5.0


def bounded_stop(grace: float = STOP_GRACE_S) -> None:
    """End the process ``grace`` seconds after the first SIGINT or SIGTERM, whatever the main
    thread is doing: a backstop for a stop that hangs in rclpy. The signal's Python handler only
    runs once the main thread is back from C code; the C-level handler also writes the signal to a
    pipe (``signal.set_wakeup_fd``), which a thread reads. Call from the main thread."""
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)

    def watch() -> None:
        os.read(r, 1)
        time.sleep(grace)
        print(f"ppod view: not stopped {grace:g} s after the signal; exiting. Where each thread was:", flush=True)
        faulthandler.dump_traceback(file=sys.stdout, all_threads=True)
        sys.stdout.flush()
        os._exit(0)

    threading.Thread(target=watch, name="ppod-view-stop", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.rate <= 0:
        print(f"ppod view: --rate must be > 0, got {args.rate:g}", file=sys.stderr)
        return 2
    if args.overrides and not args.config:
        print("ppod view: --set changes the config: it needs --config", file=sys.stderr)
        return 2
    cfg = None
    if args.config:
        from ppod_ros.core.config import ConfigError, load_config

        try:
            cfg = load_config(args.config, args.overrides)
        except ConfigError as exc:
            print(f"ppod view: {exc}", file=sys.stderr)
            return 2
    if args.out is not None and cfg is None:
        print("ppod view: --out (capture) needs --config", file=sys.stderr)
        return 2
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        print("ppod view: needs aiohttp: pip install -c constraints.txt -e '.[view]'", file=sys.stderr)
        return 2
    from ppod_ros.ros.environment import apply_ros_defaults, effective_domain_id
    from ppod_ros.tools.view.model import CaptureController, Teleop, Tiles, ViewModel
    from ppod_ros.tools.view.node import ViewNode
    from ppod_ros.tools.view.web import WebServer

    try:
        apply_ros_defaults(args.domain_id)
        domain = effective_domain_id()
    except ValueError as exc:
        print(f"ppod view: {exc}", file=sys.stderr)
        return 2
    warning = host_warning(args.host)
    info = {
        "config": args.config,
        "task": cfg.task if cfg is not None else None,
        "domain_id": domain,
        "host_warning": warning,
        "slot_prefix": cfg.ros.slot_prefix if cfg is not None else args.slot_prefix,
    }
    model = ViewModel(
        tiles=Tiles(max_hz=args.fps),
        teleop=Teleop(rate_hz=args.rate, speed=args.speed, turn=args.turn),
        info=info,
    )
    from ppod_ros.core.config import ConfigError

    try:
        node = ViewNode(
            model,
            cfg=cfg,
            domain_id=args.domain_id,
            slot_prefix=args.slot_prefix,
            camera=args.camera,
            executor=args.executor,
        )
    except ConfigError as exc:  # e.g. an env id that does not exist
        print(f"ppod view: {exc}", file=sys.stderr)
        return 2
    if cfg is not None and args.out is not None:
        model.capture = CaptureController(
            args.out,
            node.capture_factory,
            cfg.task,
            success_threshold=float(cfg.replay.success_threshold),
            meta={"env_id": cfg.env_id},
            timeout=args.capture_timeout,
            log=lambda line: print(f"capture: {line}", flush=True),
        )
    server = WebServer(model, args.host, args.port, frame_period=1.0 / max(args.fps, 1.0))
    bridge = None
    try:
        try:
            server.start()
        except OSError as exc:
            print(f"ppod view: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 2
        if args.foxglove:
            from ppod_ros.tools.view.foxglove_bridge import FoxgloveBridge, FoxgloveMissing

            try:
                bridge = FoxgloveBridge(model, node, host=args.host, port=args.foxglove_port)
            except FoxgloveMissing as exc:
                print(f"ppod view: {exc}", file=sys.stderr)
                return 2
            print(f"ppod view: Foxglove WebSocket on ws://{args.host}:{bridge.port}", flush=True)
        if warning:
            print(warning, file=sys.stderr, flush=True)
        host = f"[{args.host}]" if ":" in args.host else args.host
        print(f"ppod view: serving http://{host}:{server.port}/ (ROS_DOMAIN_ID={domain})", flush=True)
        # SIGINT and SIGTERM only ask the loop to stop: a KeyboardInterrupt raised wherever the
        # signal lands (inside an executor callback) left the view unable to stop (docs/view.md)
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda _s, _f: stop.set())
        signal.signal(signal.SIGTERM, lambda _s, _f: stop.set())
        bounded_stop()
        while not stop.is_set():
            node.spin(0.05)
            if bridge is not None:
                bridge.tick()
    except KeyboardInterrupt:
        pass
    finally:
        if bridge is not None:
            bridge.close()
        server.stop()
        node.close()
    print("ppod view: stopped", flush=True)
    return 0
