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
  the task, seeded like the simulator's slot (``seed * 1000 + slot``), stepped with every action
  the simulator reports as executed. The shadow's observation is compared with the simulator's at
  every step, so a simulator that did not start fresh with the same config is reported, not
  silently recorded.
* ``none``: any other ``cmd_vel`` publisher (a joystick node, a script).

:class:`DemoWriter` is the transport-free part (step messages in, bags out); :class:`CaptureNode`
is the rclpy adapter.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ppod_ros.core.episode import Episode, EpisodeRecorder, write_episode
from ppod_ros.core.protocol import StepMsg

__all__ = ["DemoWriter", "KEY_BINDINGS", "key_to_twist", "ShadowTeleop", "CaptureNode", "main"]


class DemoWriter:
    """Builds episodes from one slot's :class:`StepMsg` stream and writes the ones to keep.

    ``on_step(msg)`` returns ``(episode, path)`` when an episode ends (``path`` is None for a
    failure that is not kept), else None. Episodes get ``meta`` (``task``, ``source`` ``teleop`` by
    default), their uid, length, return and ``success = return > success_threshold``.
    """

    def __init__(self, out_dir: str | Path, task: str, *, keep_failures: bool = False,
                 success_threshold: float = 0.0, meta: dict | None = None, stem: str = "demo"):
        self.out_dir = Path(out_dir)
        self.keep_failures = keep_failures
        self.stem = stem
        self.recorder = EpisodeRecorder({"task": task, "source": "teleop", **(meta or {})},
                                        wait_for_value=False, success_threshold=success_threshold)
        self.kept: list[Path] = []
        self.finished = 0
        self.successes = 0

    def next_path(self) -> Path:
        i = 0
        while (p := self.out_dir / f"{self.stem}_{i:03d}.mcap").exists():
            i += 1
        return p

    def on_step(self, msg: StepMsg) -> tuple[Episode, Path | None] | None:
        ep = self.recorder.on_step(msg)
        if ep is None:
            return None
        self.finished += 1
        self.successes += int(ep.success)
        if not (ep.success or self.keep_failures):
            return ep, None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.next_path()
        write_episode(path, ep)
        self.kept.append(path)
        return ep, path

    def abort(self) -> None:
        """Drop the partial episode (a new one is about to start, or the recorder stops)."""
        self.recorder.abort()


# --- keyboard ----------------------------------------------------------------------------------
# teleop_twist_keyboard's layout: key -> (linear.x sign, angular.z sign)
KEY_BINDINGS: dict[str, tuple[int, int]] = {
    "i": (1, 0), "o": (1, -1), "u": (1, 1),
    "j": (0, 1), "l": (0, -1), "k": (0, 0), " ": (0, 0),
    ",": (-1, 0), ".": (-1, 1), "m": (-1, -1),
}


def key_to_twist(key: str, speed: float = 1.0, turn: float = 1.0) -> tuple[float, float] | None:
    """``(linear.x, angular.z)`` for a key of :data:`KEY_BINDINGS`, None for any other key.

    Backing up while turning follows teleop_twist_keyboard: ``.`` is backward with a positive
    angular.z, ``m`` with a negative one.
    """
    b = KEY_BINDINGS.get(key.lower() if len(key) == 1 else key)
    if b is None:
        return None
    return b[0] * float(speed), b[1] * float(turn)


class _Keyboard:
    """Non-blocking single-key input from a terminal (cbreak mode, restored on close)."""

    def __init__(self, stream=None):
        import termios
        import tty

        self.stream = stream or sys.stdin
        if not self.stream.isatty():
            raise OSError("--teleop keyboard needs a terminal on stdin")
        self.fd = self.stream.fileno()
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

        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)


# --- scripted --------------------------------------------------------------------------------
class ShadowTeleop:
    """The arena tele-operator on a shadow copy of the simulator's env (see the module doc).

    ``on_step(msg)`` advances the shadow with the executed action of ``msg`` (a reset at
    ``t == 0``), checks the observation against ``msg.obs`` and returns the operator's next
    ``(linear.x, angular.z)``; ``None`` once the episode is over. Raises ``RuntimeError`` when the
    shadow and the simulator disagree.
    """

    def __init__(self, cfg: dict, slot: int = 0):
        from ppod_ros.envs.teleop import ArenaTeleop
        from ppod_ros.ros.environment import make_env

        self.env = make_env(cfg)
        self.op = ArenaTeleop.for_env(self.env.unwrapped)
        self.seed = int(cfg["seed"]) * 1000 + int(slot)  # sim_node's seeding of slot k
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
                f"before the recorder.")
        if msg.terminated or msg.truncated:
            return None
        return self.op.twist(self.info)

    def close(self) -> None:
        self.env.close()


# --- ROS ---------------------------------------------------------------------------------------
class CaptureNode:
    """The rclpy side: reset client, paired subscriptions, ``cmd_vel`` publisher, on a
    :class:`ppod_ros.tools.topic_tools.CliSession` (own context) with a visible node ``demo_recorder``."""

    def __init__(self, cfg: dict, writer: DemoWriter, *, slot: int = 0, teleop: str = "none",
                 n: int = 1, domain_id: int | None = None, pause: float = 1.0, log=print,
                 speed: float = 1.0, turn: float = 1.0):
        from ppod_ros.ros import codecs as rc
        from ppod_ros.ros.environment import env_spaces
        from ppod_ros.tools.topic_tools import CliSession
        from ppod_ros.ros.topics import qos, slot_topic

        self.rc = rc
        self.writer, self.slot, self.n, self.pause, self.log = writer, int(slot), int(n), float(pause), log
        self.speed, self.turn = float(speed), float(turn)
        obs_space, action_space = env_spaces(cfg)
        self.codec = rc.ObsCodec.from_space(obs_space)
        self.action_spec = rc.ActionSpec.from_space(action_space)
        self.shadow = ShadowTeleop(cfg, slot) if teleop == "scripted" else None
        self.keyboard = _Keyboard() if teleop == "keyboard" else None
        self.twist = (0.0, 0.0)

        # the ROS defaults (LOCALHOST discovery unless the user set it) apply before rclpy starts
        self.session = CliSession(domain_id, node_name="demo_recorder")
        from geometry_msgs.msg import Twist
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        self.Twist, self.Trigger = Twist, Trigger
        self.node = self.session.node
        prefix = cfg["ros"]["slot_prefix"]
        train_qos = qos("training")
        self.node.create_subscription(self.codec.msg_type, slot_topic(prefix, slot, self.codec.kind),
                                      self._on_obs, train_qos, raw=True)
        self.node.create_subscription(Float64MultiArray, slot_topic(prefix, slot, "step"),
                                      self._on_record, train_qos, raw=True)
        self.cmd_pub = self.node.create_publisher(Twist, slot_topic(prefix, slot, "cmd_vel"), 10)
        self.reset_cli = self.node.create_client(Trigger, slot_topic(prefix, slot, "reset"))
        self.reset_name = self.reset_cli.srv_name
        self.pairer = rc.StepPairer()
        self.uid: int | None = None
        self.last_t = -1
        self.last_heard = 0.0
        self.reset_at = 0.0
        self.stash: list[StepMsg] = []
        self.state = "waiting_sim"  # -> resetting -> recording -> (pause) -> resetting ...
        self.next_reset_at = 0.0
        self.error: str | None = None
        self.quit = False
        self.n_dropped, self.last_dropped = 0, ""  # malformed messages

    # -- stream --
    def _on_obs(self, msg) -> None:
        try:
            uid, t, obs = self.codec.decode(msg)
        except self.rc.MessageError as exc:
            self._drop(exc.detail)
            return
        step = self.pairer.add_obs(self.slot, uid, t, obs)
        if step is not None:
            self._on_step(step)

    def _on_record(self, msg) -> None:
        try:
            rec = self.rc.decode_step(msg, self.action_spec)
        except self.rc.MessageError as exc:
            self._drop(exc.detail)
            return
        step = self.pairer.add_record(self.slot, rec)
        if step is not None:
            self._on_step(step)

    def _drop(self, detail: str) -> None:
        self.n_dropped += 1
        self.last_dropped = detail

    def _on_step(self, step: StepMsg) -> None:
        if self.state == "resetting":
            self.stash.append(step)  # the episode's first steps can arrive before the reset's answer
            return
        if self.state != "recording" or step.episode != self.uid:
            return  # another episode (an earlier one re-sent, or not started by this recorder)
        if step.t <= self.last_t:
            return  # a re-sent step (a lockstep simulator re-sends an unanswered one): no progress
        self.last_t = step.t
        self.last_heard = time.monotonic()
        if self.shadow is not None:
            try:
                twist = self.shadow.on_step(step)
            except RuntimeError as exc:
                self.error = str(exc)
                return
            if twist is not None:
                self._publish(twist)
            if step.t == 0:  # the first episode's seed is known (and checked by the shadow)
                meta = self.writer.recorder.meta
                if self.shadow.episode_seed is None:
                    meta.pop("seed", None)
                else:
                    meta["seed"] = self.shadow.episode_seed
        done = self.writer.on_step(step)
        if done is None:
            return
        ep, path = done
        kept = len(self.writer.kept)
        where = f"-> {path}" if path is not None else "not kept (a failure; --keep-failures keeps it)"
        self.log(f"episode {self.writer.finished}: {len(ep)} steps, return {ep.ret:.3f}, "
                 f"{'success' if ep.success else 'failure'} {where}  [{kept}/{self.n}]")
        self._publish((0.0, 0.0))
        self.twist = (0.0, 0.0)
        self.state = "pause"
        self.next_reset_at = time.monotonic() + self.pause

    def _publish(self, twist) -> None:
        msg = self.Twist()
        msg.linear.x, msg.angular.z = float(twist[0]), float(twist[1])
        self.cmd_pub.publish(msg)

    # -- episode starts --
    def _reset(self) -> None:
        self.state = "resetting"
        self.stash = []
        self.reset_at = time.monotonic()
        fut = self.reset_cli.call_async(self.Trigger.Request())
        fut.add_done_callback(self._on_reset_done)

    def _on_reset_done(self, fut) -> None:
        try:
            resp = fut.result()
            self.uid = int(resp.message) if resp.success else None
        except Exception as exc:  # noqa: BLE001
            self.error = f"reset of slot {self.slot} failed: {exc!r}"
            return
        if self.uid is None:
            self.error = f"the simulator could not start an episode: {resp.message}"
            return
        self.writer.abort()
        self.state = "recording"
        self.last_t = -1
        self.last_heard = time.monotonic()
        self.log(f"episode {self.writer.finished + 1} started (uid {self.uid})")
        stashed, self.stash = self.stash, []
        for step in sorted((m for m in stashed if m.episode == self.uid), key=lambda m: m.t):
            self._on_step(step)

    def tick(self) -> None:
        now = time.monotonic()
        if self.keyboard is not None:
            for ch in self.keyboard.keys():
                if ch in ("q", "Q", "\x03"):
                    self.quit = True
                tw = key_to_twist(ch, self.speed, self.turn)
                if tw is not None:
                    self.twist = tw
            if self.state == "recording":
                self._publish(self.twist)
        if self.state == "waiting_sim" and self.reset_cli.service_is_ready():
            self._reset()
        elif self.state == "pause" and now >= self.next_reset_at and len(self.writer.kept) < self.n:
            self._reset()

    @property
    def finished(self) -> bool:
        return len(self.writer.kept) >= self.n or self.quit or self.error is not None

    def run(self, timeout: float = 0.0) -> int:
        """Spin until ``n`` episodes are kept (0), an error (1: also ``timeout`` s without a step
        in a running episode), or ``timeout`` s without the simulator's reset service (2);
        ``timeout`` 0 waits forever."""
        t0 = time.monotonic()
        self.log(f"waiting for {self.reset_name} ...")
        while not self.finished:
            self.session.spin(0.05)
            self.tick()
            if timeout > 0 and self.state == "waiting_sim" and time.monotonic() - t0 > timeout:
                self.log(f"no simulator answers {self.reset_name} after {timeout:.0f} s "
                         "(is sim_node running with ros.mode realtime, on this ROS_DOMAIN_ID?)")
                return 2
            if timeout > 0 and self.state == "recording" and time.monotonic() - self.last_heard > timeout:
                self.error = (f"no step from the simulator for {timeout:.0f} s in episode {self.uid} "
                              "(is sim_node in ros.mode realtime?): the partial episode is dropped")
            if timeout > 0 and self.state == "resetting" and time.monotonic() - self.reset_at > timeout:
                self.error = f"{self.reset_name} did not answer within {timeout:.0f} s"
        if self.n_dropped:
            self.log(f"{self.n_dropped} malformed message(s) dropped, the last: {self.last_dropped}")
        if self.error is not None:
            self.log(f"error: {self.error}")
            return 1
        if self.quit and self.writer.recorder.active:
            self.log(f"quit: the partial episode ({self.writer.recorder.t} steps) is dropped")
        return 0

    def close(self) -> None:
        if self.keyboard is not None:
            self.keyboard.close()
        if self.shadow is not None:
            self.shadow.close()
        self.session.close()


KEYBOARD_HELP = """keyboard tele-op (teleop_twist_keyboard layout), the command holds until the next key:
   u  i  o        i forward   , backward   j / l turn left / right
   j  k  l        u o m . combine them     k or space stop
   m  ,  .        q quits"""


def add_record_parser(sub) -> None:
    rec = sub.add_parser("record", help="capture demonstrations from a realtime sim_node over ROS (tele-op)",
                         description="Tele-operate a realtime sim_node over ROS and write each episode as a demonstration bag.")
    rec.add_argument("--config", required=True, help="the task's config file (the simulator's)")
    rec.add_argument("--out", type=Path, required=True, help="folder for the bags (created; existing files are kept)")
    rec.add_argument("--n", type=int, default=1, help="stop after this many kept episodes (default 1)")
    rec.add_argument("--teleop", choices=("keyboard", "scripted", "none"), default="keyboard",
                     help="who drives: this terminal, the arena tasks' scripted operator, or another cmd_vel publisher")
    rec.add_argument("--slot", type=int, default=0, help="env slot to record (default 0)")
    rec.add_argument("--keep-failures", action="store_true", help="also write unsuccessful episodes")
    rec.add_argument("--pause", type=float, default=1.0, help="seconds between the end of an episode and the next reset")
    rec.add_argument("--timeout", type=float, default=30.0, help="give up if no simulator appears within this (s; 0 = wait)")
    rec.add_argument("--speed", type=float, default=1.0, help="keyboard: linear.x of a forward key")
    rec.add_argument("--turn", type=float, default=1.0, help="keyboard: angular.z of a turn key")
    rec.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)")
    rec.add_argument("--set", dest="overrides", action="append", default=[], metavar="GROUP.KEY=VALUE",
                     help="override a config parameter, e.g. --set seed=3 (repeatable)")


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

        if not any(str(cfg.get("task", "")).startswith(t) for t in ARENA_TASKS):
            print(f"ppod demos record: --teleop scripted drives the arena tasks only, not '{cfg.get('task')}'",
                  file=sys.stderr)
            return 2
    writer = DemoWriter(args.out, cfg["task"], keep_failures=args.keep_failures,
                        success_threshold=float(cfg["replay"].get("success_threshold", 0.0)),
                        meta={"env_id": cfg["env_id"]})
    try:
        node = CaptureNode(cfg, writer, slot=args.slot, teleop=args.teleop, n=args.n, domain_id=args.domain_id,
                           pause=args.pause, speed=args.speed, turn=args.turn,
                           log=lambda m: print(m, flush=True))
    except OSError as exc:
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
    print(f"{len(writer.kept)} episode(s) written to {args.out} ({writer.finished} finished, "
          f"{writer.successes} successful)")
    return code
