"""``ppod demos record``: capture demonstrations from a simulator's step topics over ROS.

The simulator runs in real time (``sim_node`` with ``ros.mode: realtime``) and steps on the latest
``geometry_msgs/Twist`` on its slot's ``cmd_vel``. The recorder starts each episode through the
slot's ``reset`` service, pairs the slot's observation and step record by ``(episode, t)``, and
writes every finished episode (only the successful ones unless ``--keep-failures``) as one bag in
the episode format (``demo_000.mcap``, ``demo_001.mcap``, ... : the first free names, nothing is
overwritten). It stops after ``--n`` kept episodes or on Ctrl-C (a partial episode is dropped).

Who drives (``--teleop``):

* ``keyboard``: this terminal, in the layout of ROS's ``teleop_twist_keyboard`` (which is not
  available as a wheel)::

        u i o     i forward, , backward, j / l turn left / right,
        j k l     u o m . combine them, k or space stop; the command holds until the next key
        m , .     q (or Ctrl-C) quits

* ``scripted``: the arena tasks' privileged tele-operator (:class:`ppod_ros.envs.teleop.ArenaTeleop`)
  drives through ``cmd_vel``. It reads the privileged state from a *shadow* env: a second copy of
  the task, seeded like the simulator's slot (``live_seeds``: ``seed * 1000 + slot`` on a fresh
  sim), stepped with every action the simulator reports as executed. The shadow's observation is
  compared with the simulator's at every step, so a simulator that did not start fresh with the
  same config is reported, not silently recorded.
* ``none``: any other ``cmd_vel`` publisher (a joystick node, a script).

The transport-free part lives in :mod:`ppod_ros.core.sessions.capture`: :class:`DemoWriter` (step
messages in, bags out) and :class:`CaptureSession` (the reset/record/pause state machine, the
keyboard map, the timeouts and the final report). :class:`CaptureNode` is the thin rclpy adapter:
it decodes and pairs the slot's messages, hands them to the session, and carries out what the
session asks (publish on ``cmd_vel``, call ``reset``, log).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ppod_ros.core.config import add_set_argument
from ppod_ros.core.protocol import StepMsg
from ppod_ros.core.sessions.capture import KEY_BINDINGS, CaptureSession, DemoWriter, key_to_twist
from ppod_ros.core.sessions.pairing import StepPairer

if TYPE_CHECKING:
    from ppod_ros.core.config import Config

__all__ = ["DemoWriter", "KEY_BINDINGS", "key_to_twist", "ShadowTeleop", "CaptureNode", "main"]


class _Keyboard:
    """Non-blocking single-key input from a terminal: cbreak mode from :meth:`start`, restored on close."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdin
        if not self.stream.isatty():
            raise OSError("--teleop keyboard needs a terminal on stdin")
        self.fd = self.stream.fileno()
        self._saved: list | None = None

    def start(self) -> None:
        import termios
        import tty

        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)

    def keys(self) -> str:
        import os
        import select

        out = ""
        while select.select([self.fd], [], [], 0.0)[0]:
            ch = os.read(self.fd, 1)
            if not ch:
                break
            out += ch.decode(errors="ignore")
        return out

    def close(self) -> None:
        import termios

        if self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None


# --- scripted --------------------------------------------------------------------------------
class ShadowTeleop:
    """The arena tele-operator on a shadow copy of the simulator's env (see the module doc).

    ``on_step(msg)`` advances the shadow with the executed action of ``msg`` (a reset at
    ``t == 0``), checks the observation against ``msg.obs`` and returns the operator's next
    ``(linear.x, angular.z)``; ``None`` once the episode is over. Raises ``RuntimeError`` when the
    shadow and the simulator disagree.
    """

    def __init__(self, cfg: Config, slot: int = 0):
        from ppod_ros.algo.sources import live_seeds
        from ppod_ros.envs.teleop import ArenaTeleop
        from ppod_ros.experiment import make_env

        self.env = make_env(cfg)
        self.op = ArenaTeleop.for_env(self.env.unwrapped)
        # sim_node's seeding of slot k
        self.seed = live_seeds(cfg, [slot], cfg.ros.sitting, cfg.ros.restarts)[int(slot)]
        self._seeded = False
        self.episode_seed: int | None = None  # the reset seed of the current episode, if it had one
        self.info: dict = {}
        self.t = -1

    def on_step(self, msg: StepMsg) -> tuple[float, float] | None:
        if msg.t == 0:
            if not self._seeded:
                obs, self.info = self.env.reset(seed=self.seed)
                self._seeded = True
                self.episode_seed = self.seed
            else:
                obs, self.info = self.env.reset()
                self.episode_seed = None  # continues the env's RNG: not reproducible from a seed
            self.op.reset()
        else:
            if msg.t != self.t + 1:
                raise RuntimeError(f"scripted tele-op: step {msg.key} after t = {self.t}; a step was lost")
            obs, _, terminated, truncated, self.info = self.env.step(int(np.asarray(msg.action).reshape(-1)[0]))
            if bool(terminated) != bool(msg.terminated) or bool(truncated) != bool(msg.truncated):
                raise RuntimeError(f"scripted tele-op: the shadow env ended differently at {msg.key}")
        self.t = msg.t
        if not np.array_equal(np.asarray(obs), np.asarray(msg.obs)):
            raise RuntimeError(
                f"scripted tele-op: the shadow env's observation differs from the simulator's at {msg.key}. "
                f"Start the simulator fresh, with the same config and seed (slot seed {self.seed}), "
                f"before the recorder."
            )
        if msg.terminated or msg.truncated:
            return None
        return self.op.twist(self.info)

    def close(self) -> None:
        self.env.close()


# --- ROS ---------------------------------------------------------------------------------------
class CaptureNode:
    """The rclpy side of :class:`CaptureSession`: reset client, paired subscriptions, ``cmd_vel``
    publisher, on a :class:`ppod_ros.tools.topic_tools.CliSession` (own context) with a visible node
    ``demo_recorder``. It is the session's :class:`~ppod_ros.core.sessions.capture.CapturePort`;
    every decision (what to record, when to reset, when to give up) is the session's."""

    def __init__(
        self,
        cfg: Config,
        writer: DemoWriter,
        *,
        slot: int = 0,
        teleop: str = "none",
        n: int = 1,
        domain_id: int | None = None,
        pause: float = 1.0,
        log=print,
        speed: float = 1.0,
        turn: float = 1.0,
    ):
        from ppod_ros.experiment import make_env
        from ppod_ros.ros import codecs as rc
        from ppod_ros.tools.topic_tools import CliSession

        self.rc = rc
        self.writer, self.slot, self._log = writer, int(slot), log
        env = make_env(cfg)  # for its spaces only
        try:
            self.codec = rc.ObsCodec.from_space(env.observation_space)
            self.action_spec = rc.ActionSpec.from_space(env.action_space)
        finally:
            env.close()
        self.shadow: ShadowTeleop | None = None
        self.keyboard: _Keyboard | None = None
        self.session: CliSession | None = None
        try:
            self._start(cfg, slot, teleop, n, domain_id, pause, speed, turn)
        except BaseException:  # whatever was started stops, and the terminal is given back as it was
            self.close()
            raise

    def _start(self, cfg, slot, teleop, n, domain_id, pause, speed, turn) -> None:
        from ppod_ros.ros.topics import qos, slot_topic
        from ppod_ros.tools.topic_tools import CliSession

        writer = self.writer
        self.keyboard = _Keyboard() if teleop == "keyboard" else None  # a terminal is needed: checked first
        self.shadow = ShadowTeleop(cfg, slot) if teleop == "scripted" else None
        # the ROS defaults (LOCALHOST discovery unless the user set it) apply before rclpy starts
        self.session = CliSession(domain_id, node_name="demo_recorder")
        from geometry_msgs.msg import Twist
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        self.Twist, self.Trigger = Twist, Trigger
        self.node = self.session.node
        prefix = cfg.ros.slot_prefix
        train_qos = qos("training")
        self.node.create_subscription(
            self.codec.msg_type, slot_topic(prefix, slot, self.codec.kind), self._on_obs, train_qos, raw=True
        )
        self.node.create_subscription(
            Float64MultiArray, slot_topic(prefix, slot, "step"), self._on_record, train_qos, raw=True
        )
        self.cmd_pub = self.node.create_publisher(Twist, slot_topic(prefix, slot, "cmd_vel"), 10)
        self.reset_cli = self.node.create_client(Trigger, slot_topic(prefix, slot, "reset"))
        self._reset_future = None  # the latest reset request (an earlier one's answer goes nowhere)
        self.reset_name = self.reset_cli.srv_name
        self.pairer = StepPairer()
        self.capture = CaptureSession(
            writer,
            self,
            n=n,
            pause=pause,
            slot=self.slot,
            reset_name=self.reset_name,
            keys=self.keyboard.keys if self.keyboard is not None else None,
            shadow=self.shadow,
            speed=speed,
            turn=turn,
        )
        if self.keyboard is not None:  # last: the terminal leaves cooked mode once nothing else can fail
            self.keyboard.start()

    # -- callbacks -> session --
    def _on_obs(self, msg) -> None:
        try:
            uid, t, obs = self.codec.decode(msg)
        except self.rc.MessageError as exc:
            self.capture.on_malformed(exc.detail)
            return
        step = self.pairer.add_obs(self.slot, uid, t, obs)
        if step is not None:
            self.capture.on_step(step, time.monotonic())

    def _on_record(self, msg) -> None:
        try:
            rec = self.rc.decode_step(msg, self.action_spec)
        except self.rc.MessageError as exc:
            self.capture.on_malformed(exc.detail)
            return
        step = self.pairer.add_record(self.slot, rec)
        if step is not None:
            self.capture.on_step(step, time.monotonic())

    def _on_reset_done(self, fut) -> None:
        if fut is not self._reset_future:
            return  # an earlier request's answer, after it was sent again
        now = time.monotonic()
        try:
            resp = fut.result()
        except Exception as exc:  # noqa: BLE001
            self.capture.on_reset_error(exc, now)
            return
        self.capture.on_reset_answer(bool(resp.success), str(resp.message), now)

    # -- the session's port --
    def publish_twist(self, linear: float, angular: float) -> None:
        msg = self.Twist()
        msg.linear.x, msg.angular.z = float(linear), float(angular)
        self.cmd_pub.publish(msg)

    def request_reset(self) -> bool:
        if not self.reset_cli.service_is_ready():
            return False
        fut = self.reset_cli.call_async(self.Trigger.Request())
        if self._reset_future is not None and not self._reset_future.done():
            self.reset_cli.remove_pending_request(self._reset_future)  # sent again: only the latest answers
        self._reset_future = fut
        fut.add_done_callback(self._on_reset_done)
        return True

    def log(self, text: str) -> None:
        self._log(text)

    # -- running --
    @property
    def finished(self) -> bool:
        return self.capture.finished

    def run(self, timeout: float = 0.0) -> int:
        """Spin until the session decides: ``n`` episodes kept (0), an error (1: also ``timeout`` s
        without a step in a running episode or an answer to a reset), or ``timeout`` s without the
        simulator's reset service (2); ``timeout`` 0 waits forever."""
        assert self.session is not None, "run() after close()"
        self.capture.start(time.monotonic(), timeout)
        while True:
            self.session.spin(0.05)
            code = self.capture.tick(time.monotonic())
            if code is not None:
                return code

    def close(self) -> None:
        if self.keyboard is not None:
            self.keyboard.close()
            self.keyboard = None
        if self.shadow is not None:
            self.shadow.close()
            self.shadow = None
        if self.session is not None:
            self.session.close()
            self.session = None


KEYBOARD_HELP = """keyboard tele-op (teleop_twist_keyboard layout), the command holds until the next key:
   u  i  o        i forward   , backward   j / l turn left / right
   j  k  l        u o m . combine them     k or space stop
   m  ,  .        q quits"""


def add_record_parser(sub) -> None:
    rec = sub.add_parser(
        "record",
        help="capture demonstrations from a realtime sim_node over ROS (tele-op)",
        description="Tele-operate a realtime sim_node over ROS and write each episode as a demonstration bag.",
    )
    rec.add_argument("--config", required=True, help="the task's config file (the simulator's)")
    rec.add_argument("--out", type=Path, required=True, help="folder for the bags (created; existing files are kept)")
    rec.add_argument("--n", type=int, default=1, help="stop after this many kept episodes (default 1)")
    rec.add_argument(
        "--teleop",
        choices=("keyboard", "scripted", "none"),
        default="keyboard",
        help="who drives: this terminal, the arena tasks' scripted operator, or another cmd_vel publisher",
    )
    rec.add_argument("--slot", type=int, default=0, help="env slot to record (default 0)")
    rec.add_argument("--keep-failures", action="store_true", help="also write unsuccessful episodes")
    rec.add_argument(
        "--pause", type=float, default=1.0, help="seconds between the end of an episode and the next reset"
    )
    rec.add_argument(
        "--timeout", type=float, default=30.0, help="give up if no simulator appears within this (s; 0 = wait)"
    )
    rec.add_argument("--speed", type=float, default=1.0, help="keyboard: linear.x of a forward key")
    rec.add_argument("--turn", type=float, default=1.0, help="keyboard: angular.z of a turn key")
    rec.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)")
    add_set_argument(rec, "seed=3", "a config parameter")


def main(args) -> int:
    from ppod_ros.core.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as exc:
        print(f"ppod demos record: {exc}", file=sys.stderr)
        return 2
    if args.n < 1:
        print("ppod demos record: --n must be at least 1", file=sys.stderr)
        return 2
    if args.teleop == "scripted":
        from ppod_ros.envs import ARENA_TASKS

        if not any(str(cfg.task).startswith(t) for t in ARENA_TASKS):
            print(
                f"ppod demos record: --teleop scripted drives the arena tasks only, not '{cfg.task}'", file=sys.stderr
            )
            return 2
    writer = DemoWriter(
        args.out,
        cfg.task,
        keep_failures=args.keep_failures,
        success_threshold=float(cfg.replay.success_threshold),
        meta={"env_id": cfg.env_id},
    )
    try:
        writer.prepare()
    except OSError as exc:
        print(f"ppod demos record: cannot write demonstrations to {args.out}: {exc}", file=sys.stderr)
        return 2
    try:
        node = CaptureNode(
            cfg,
            writer,
            slot=args.slot,
            teleop=args.teleop,
            n=args.n,
            domain_id=args.domain_id,
            pause=args.pause,
            speed=args.speed,
            turn=args.turn,
            log=lambda m: print(m, flush=True),
        )
    except (OSError, ValueError, ConfigError) as exc:  # no terminal, a bad domain id, a bad env
        print(f"ppod demos record: {exc}", file=sys.stderr)
        return 2
    if args.teleop == "keyboard":
        print(KEYBOARD_HELP, flush=True)
    code = 0
    try:
        code = node.run(timeout=args.timeout)
    except KeyboardInterrupt:
        print("interrupted: the partial episode is dropped", flush=True)
        code = 130 if not writer.kept else 0
    finally:
        node.close()
    print(
        f"{len(writer.kept)} episode(s) written to {args.out} ({writer.finished} finished, "
        f"{writer.successes} successful)"
    )
    return code
