"""The state machine of ``ppod demos record``, without rclpy: reset, stash, record, pause, repeat.

:class:`CaptureSession` is what :class:`ppod_ros.tools.capture.CaptureNode` used to do inside its
rclpy callbacks, moved here so that every transition and timeout is unit-tested without DDS. The
node decodes and pairs the slot's messages into :class:`StepMsg` and hands them in; it carries out
what the session asks through a :class:`CapturePort` (publish a ``cmd_vel`` twist, call the slot's
``reset`` service, log a line). Time is passed in explicitly (``now``, monotonic seconds).

The cycle, per kept episode::

    waiting_sim --(reset service ready, request sent)--> resetting --(answer: uid)--> recording
        ^                                                   ^                            |
        |                                    pause elapsed  |      terminal step written |
     (start)                                               pause <-----------------------+

* The first steps of an episode can arrive before the reset's answer (the simulator starts the
  episode, then answers): while ``resetting`` every step is stashed, and the answer replays the
  stash's steps of the new uid in ``t`` order.
* Steps of other episodes (an earlier one re-sent, one this recorder did not start) and re-sent
  steps (``t`` not past the last one: a lockstep simulator re-sends an unanswered step) are ignored.
* Who drives is injected: ``keys`` (a callable returning the characters typed since the last call:
  the keyboard, the command holds until the next key and is re-published every tick while
  recording) and/or ``shadow`` (the scripted tele-operator's shadow env, which answers every step
  with the next twist and knows the episode's reset seed).

:class:`DemoWriter` (steps in, bags out) lives here too: the session is its only driver.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from ppod_ros.core.episode import Episode, EpisodeRecorder
from ppod_ros.core.protocol import StepMsg
from ppod_ros.io.bags import write_episode

__all__ = [
    "DemoWriter",
    "KEY_BINDINGS",
    "QUIT_KEYS",
    "key_to_twist",
    "CapturePort",
    "ShadowOperator",
    "CaptureSession",
    "WAITING_SIM",
    "RESETTING",
    "RECORDING",
    "PAUSE",
]


class DemoWriter:
    """Builds episodes from one slot's :class:`StepMsg` stream and writes the ones to keep.

    ``on_step(msg)`` returns ``(episode, path)`` when an episode ends (``path`` is None for a
    failure that is not kept), else None. Episodes get ``meta`` (``task``, ``source`` ``teleop`` by
    default), their uid, length, return and ``success = return > success_threshold``.
    """

    def __init__(
        self,
        out_dir: str | Path,
        task: str,
        *,
        keep_failures: bool = False,
        success_threshold: float = 0.0,
        meta: dict | None = None,
        stem: str = "demo",
    ):
        self.out_dir = Path(out_dir)
        self.keep_failures = keep_failures
        self.stem = stem
        self.recorder = EpisodeRecorder(
            {"task": task, "source": "teleop", **(meta or {})},
            wait_for_value=False,
            success_threshold=success_threshold,
        )
        self.kept: list[Path] = []
        self.finished = 0
        self.successes = 0

    def prepare(self) -> None:
        """Check, before any episode is driven, that bags can be written to the output folder
        (``OSError`` with the reason): a demonstration must not be lost at its end. A folder that
        does not exist yet is not made here (a run that keeps nothing leaves nothing behind): its
        nearest existing parent must be a folder that can be written to."""
        import os
        import tempfile

        d = self.out_dir
        if d.exists():
            if not d.is_dir():
                raise NotADirectoryError(f"--out {d} is not a folder")
            with tempfile.NamedTemporaryFile(dir=d, prefix=".write-check-"):
                return
        parent = d.parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise NotADirectoryError(f"{parent} is not a folder")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise PermissionError(f"{parent} cannot be written to")

    def next_path(self) -> Path:
        """The first free ``<stem>_NNN.mcap``: bags already in the folder are never overwritten."""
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
    "i": (1, 0),
    "o": (1, -1),
    "u": (1, 1),
    "j": (0, 1),
    "l": (0, -1),
    "k": (0, 0),
    " ": (0, 0),
    ",": (-1, 0),
    ".": (-1, 1),
    "m": (-1, -1),
}
#: keys that end the capture (Ctrl-C arrives as a character in cbreak mode)
QUIT_KEYS = frozenset({"q", "Q", "\x03"})


def key_to_twist(key: str, speed: float = 1.0, turn: float = 1.0) -> tuple[float, float] | None:
    """``(linear.x, angular.z)`` for a key of :data:`KEY_BINDINGS`, None for any other key.

    Backing up while turning follows teleop_twist_keyboard: ``.`` is backward with a positive
    angular.z, ``m`` with a negative one.
    """
    b = KEY_BINDINGS.get(key.lower() if len(key) == 1 else key)
    if b is None:
        return None
    return b[0] * float(speed), b[1] * float(turn)


# --- the ports ---------------------------------------------------------------------------------
class CapturePort(Protocol):
    """What the session needs from its transport (the rclpy node, or a fake in the tests)."""

    def publish_twist(self, linear: float, angular: float) -> None:
        """Send ``linear.x`` / ``angular.z`` on the slot's ``cmd_vel``."""

    def request_reset(self) -> bool:
        """Call the slot's ``reset`` service without waiting; False (nothing sent) while it is not
        ready. The answer comes back through :meth:`CaptureSession.on_reset_answer` (or
        :meth:`CaptureSession.on_reset_error`); only the latest request's: a request sent again
        (its answer was lost) makes the earlier one's answer, should it still come, go nowhere."""

    def log(self, text: str) -> None:
        """One line for the user."""


class ShadowOperator(Protocol):
    """The scripted tele-operator (:class:`ppod_ros.tools.capture.ShadowTeleop`): answers each new
    step with the next ``(linear.x, angular.z)`` (None once the episode is over), raises
    ``RuntimeError`` when its shadow env disagrees with the simulator."""

    episode_seed: int | None  # the reset seed of the current episode, None if it had none

    def on_step(self, msg: StepMsg) -> tuple[float, float] | None: ...


WAITING_SIM, RESETTING, RECORDING, PAUSE = "waiting_sim", "resetting", "recording", "pause"
# A reset's answer is lost whenever the simulator has not yet matched a new client's response
# reader (the rule right after the client appears): unanswered, the request is sent again after
# this wait, doubled each time up to RESET_RETRY_MAX (as the replay node does)
# (1 s first: a slow reset answered late is reset once more, which a user would see)
RESET_RETRY_FIRST, RESET_RETRY_MAX = 1.0, 5.0
# while a reset's answer is on its way: the first STASH_LIMIT steps of each of the STASH_EPISODES
# episodes seen last (the latest request's is the newest: only its answer is delivered)
STASH_LIMIT, STASH_EPISODES = 1024, 4


class CaptureSession:
    """Records ``n`` kept episodes from one slot: starts each through the reset service, feeds the
    steps of that episode (and only those) to a :class:`DemoWriter`, pauses, starts the next.

    Inputs: :meth:`start` once, then :meth:`on_step`, :meth:`on_reset_answer` /
    :meth:`on_reset_error`, :meth:`on_malformed` as things arrive and :meth:`tick` periodically;
    :meth:`tick` returns the exit code once the capture is over (None until then):

    * 0: ``n`` episodes kept, or the user quit (a partial episode is dropped);
    * 1: an error: the reset failed or was refused, the shadow env disagreed, no answer to a reset
      within ``timeout`` s, or no new step for ``timeout`` s in a running episode (a lockstep
      simulator, which waits for an action, looks like this);
    * 2: no simulator offered the reset service within ``timeout`` s of :meth:`start`.

    ``timeout`` 0 waits forever. The final report (malformed messages, the error, a dropped partial
    episode) is logged when the code is decided (not for 2, which never got a simulator).
    """

    def __init__(
        self,
        writer: DemoWriter,
        port: CapturePort,
        *,
        n: int = 1,
        pause: float = 1.0,
        slot: int = 0,
        reset_name: str = "reset",
        keys: Callable[[], str] | None = None,
        shadow: ShadowOperator | None = None,
        speed: float = 1.0,
        turn: float = 1.0,
    ):
        self.writer, self.port = writer, port
        self.n, self.pause, self.slot, self.reset_name = int(n), float(pause), int(slot), reset_name
        self.keys, self.shadow = keys, shadow
        self.speed, self.turn = float(speed), float(turn)
        self.twist: tuple[float, float] = (0.0, 0.0)  # the keyboard's held command
        self.state = WAITING_SIM
        self.uid: int | None = None  # the episode being recorded (the reset's answer)
        self.last_t = -1
        self.last_heard = 0.0  # the last step that made progress (or the reset's answer)
        self.reset_at = 0.0  # when the current reset became due
        self.reset_sent = False  # the current reset's request went out (False: service not ready yet)
        self.sent_at = 0.0  # when the current request went out
        self.reset_tries = 0  # requests of the current reset sent again for want of an answer
        self.next_reset_at = 0.0
        self.stash: list[StepMsg] = []
        self.timeout = 0.0
        self.started_at: float | None = None
        self.error: str | None = None
        self.quit = False
        self.outcome: int | None = None
        self.n_dropped, self.last_dropped = 0, ""  # malformed messages (counted by the transport)

    # -- state ------------------------------------------------------------------------------------
    @property
    def kept(self) -> list[Path]:
        return self.writer.kept

    @property
    def finished(self) -> bool:
        """Nothing more to do: ``n`` kept, the user quit, or an error."""
        return len(self.writer.kept) >= self.n or self.quit or self.error is not None

    # -- inputs -----------------------------------------------------------------------------------
    def start(self, now: float, timeout: float = 0.0) -> None:
        """Begin waiting for the simulator; ``timeout`` (s, 0 = forever) bounds every wait."""
        self.started_at, self.timeout = float(now), float(timeout)
        self.port.log(f"waiting for {self.reset_name} ...")

    def on_malformed(self, detail: str) -> None:
        """The transport dropped a message it could not decode (reported at the end)."""
        self.n_dropped += 1
        self.last_dropped = detail

    def on_step(self, step: StepMsg, now: float) -> None:
        """A complete step (observation and record paired) of the slot."""
        if self.finished:
            return  # the first error stays the reported one; nothing is recorded after the end
        if self.state == RESETTING:
            # the episode's first steps can arrive before the reset's answer
            episodes = list(dict.fromkeys(m.episode for m in self.stash))  # in the order first seen
            if step.episode not in episodes and len(episodes) >= STASH_EPISODES:
                self.stash = [m for m in self.stash if m.episode != episodes[0]]
            if sum(m.episode == step.episode for m in self.stash) < STASH_LIMIT:
                self.stash.append(step)
            return
        if self.state != RECORDING or step.episode != self.uid:
            return  # another episode (an earlier one re-sent, or not started by this recorder)
        if step.t <= self.last_t:
            return  # a re-sent step (a lockstep simulator re-sends an unanswered one): no progress
        self.last_t = step.t
        self.last_heard = float(now)
        if self.shadow is not None:
            try:
                twist = self.shadow.on_step(step)
            except RuntimeError as exc:
                self.error = str(exc)
                return
            if twist is not None:
                self.port.publish_twist(float(twist[0]), float(twist[1]))
            if step.t == 0:  # the episode's seed is known now (and checked by the shadow)
                meta = self.writer.recorder.meta
                if self.shadow.episode_seed is None:
                    meta.pop("seed", None)
                else:
                    meta["seed"] = self.shadow.episode_seed
        done = self.writer.on_step(step)
        if done is None:
            return
        ep, path = done
        where = f"-> {path}" if path is not None else "not kept (a failure; --keep-failures keeps it)"
        self.port.log(
            f"episode {self.writer.finished}: {len(ep)} steps, return {ep.ret:.3f}, "
            f"{'success' if ep.success else 'failure'} {where}  [{len(self.writer.kept)}/{self.n}]"
        )
        self.port.publish_twist(0.0, 0.0)
        self.twist = (0.0, 0.0)
        self.state = PAUSE
        self.next_reset_at = float(now) + self.pause

    def on_reset_answer(self, ok: bool, message: str, now: float) -> None:
        """The reset service's answer: ``ok`` with the new episode's uid as ``message``, or a refusal."""
        if self.finished or self.state != RESETTING:
            return  # a late answer (after a timeout): the capture is over
        if not ok:
            self.uid = None
            self.error = f"the simulator could not start an episode: {message}"
            return
        try:
            uid = int(message)
        except ValueError as exc:
            self.on_reset_error(exc, now)
            return
        self.uid = uid
        self.writer.abort()
        self.state = RECORDING
        self.last_t = -1
        self.last_heard = float(now)
        self.port.log(f"episode {self.writer.finished + 1} started (uid {uid})")
        stashed, self.stash = self.stash, []
        for step in sorted((m for m in stashed if m.episode == uid), key=lambda m: m.t):
            self.on_step(step, now)

    def on_reset_error(self, exc: BaseException, now: float) -> None:
        """The reset call itself failed (no answer will come)."""
        if not self.finished:
            self.error = f"reset of slot {self.slot} failed: {exc!r}"

    def tick(self, now: float) -> int | None:
        """Poll the keyboard, start the next reset when due, apply the timeouts; the exit code once
        the capture is over, else None."""
        if self.outcome is not None:
            return self.outcome
        if self.started_at is None:
            raise RuntimeError("CaptureSession.tick before start")
        now = float(now)
        if self.keys is not None and not self.finished:
            for ch in self.keys():
                if ch in QUIT_KEYS:
                    self.quit = True
                tw = key_to_twist(ch, self.speed, self.turn)
                if tw is not None:
                    self.twist = tw
            if self.state == RECORDING and not self.quit:
                self.port.publish_twist(*self.twist)  # held: the simulator drops a stale cmd_vel
        if not self.finished:
            if self.state == WAITING_SIM:
                self._reset(now, fallback=WAITING_SIM)
            elif self.state == PAUSE and now >= self.next_reset_at:
                self._reset(now, fallback=RESETTING)
            elif self.state == RESETTING and not self.reset_sent:
                self.reset_sent = self.port.request_reset()  # the service went away between episodes
                self.sent_at = now
            elif self.state == RESETTING:
                wait = min(RESET_RETRY_MAX, RESET_RETRY_FIRST * 2 ** min(self.reset_tries, 16))
                if now - self.sent_at > wait and self.port.request_reset():  # its answer was lost
                    self.reset_tries += 1
                    self.sent_at = now
        if not self.finished and self.timeout > 0:
            if self.state == WAITING_SIM and now - self.started_at > self.timeout:
                self.port.log(
                    f"no simulator answers {self.reset_name} after {self.timeout:.0f} s "
                    "(is sim_node running with ros.mode realtime, on this ROS_DOMAIN_ID?)"
                )
                self.outcome = 2
                return 2
            if self.state == RECORDING and now - self.last_heard > self.timeout:
                self.error = (
                    f"no step from the simulator for {self.timeout:.0f} s in episode {self.uid} "
                    "(is sim_node in ros.mode realtime?): the partial episode is dropped"
                )
            elif self.state == RESETTING and now - self.reset_at > self.timeout:
                self.error = f"{self.reset_name} did not answer within {self.timeout:.0f} s"
        if self.finished:
            self.outcome = self._report()
        return self.outcome

    # -- internals --------------------------------------------------------------------------------
    def _reset(self, now: float, fallback: str) -> None:
        """Start an episode: the state is ``resetting`` before the request goes out, so a transport
        that answers at once finds it; a service that is not ready leaves the state ``fallback``
        (``waiting_sim`` at the start; ``resetting`` unsent between episodes, retried every tick
        and bounded by the reset timeout)."""
        self.state, self.stash, self.reset_at, self.reset_sent = RESETTING, [], now, True
        self.sent_at, self.reset_tries = now, 0
        if not self.port.request_reset():
            self.reset_sent = False
            self.state = fallback

    def _report(self) -> int:
        if self.n_dropped:
            self.port.log(f"{self.n_dropped} malformed message(s) dropped, the last: {self.last_dropped}")
        if self.error is not None:
            self.port.log(f"error: {self.error}")
            return 1
        if self.quit and self.writer.recorder.active:
            self.port.log(f"quit: the partial episode ({self.writer.recorder.t} steps) is dropped")
        return 0
