"""The simulator's slots in lockstep or in real time, without ROS.

Each slot wraps a :class:`ppod_ros.algo.sources.LiveSlot` (a gymnasium env that steps only on the
action for its pending step). The session decides what every input means:

* ``on_action``: the learner's answer. An answer for another source's episode (a replay served on
  the same topics, or a bad uid: the two cannot be told apart here) is not ours, only counted
  (``answers_not_ours``); the answer to the final step only carries a value for the record;
  an answer for a step not pending is dropped; a failing ``env.step`` abandons the episode instead
  of taking the process down.
* ``on_reset``: the reset service: a new episode (there is no auto-reset: the scheduler starts them);
  the running episode is dropped even if ``env.reset`` fails.
* ``resend_due(now)``: an unanswered step is re-published after ``resend_timeout`` (lost messages,
  late subscribers; the re-sends are also the slot's heartbeat for the replay node).
* ``realtime_tick(now)``: tele-op mode, every slot steps on the latest ``cmd_vel`` twist (none, or
  one older than ``cmd_vel_timeout``: the "none" action), with behaviour log-prob 0.

The port's ``publish(slot, step)`` puts a step on the slot's topics; ``reject(kind, detail)``
reports dropped input once per kind.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ppod_ros.algo.sources import InvalidAction, LiveSlot, StepError
from ppod_ros.core.config import RosConfig
from ppod_ros.core.protocol import ActionMsg, StepMsg


class SimPort(Protocol):
    def publish(self, slot: int, step: StepMsg) -> None: ...

    def reject(self, kind: str, detail: str) -> None: ...


@dataclass
class SimSlot:
    index: int
    live: LiveSlot
    awaiting: tuple[int, int] | None = None  # key published, its answer not yet seen
    last_step: StepMsg | None = None
    last_pub_time: float = 0.0
    twist: tuple[float, float] = (0.0, 0.0)
    twist_time: float = -1e9
    steps: int = 0
    episodes: int = 0
    resends: int = 0
    not_ours: int = 0  # answers for another episode: a replay's, a finished one's re-send, or a bad uid
    extra: dict = field(default_factory=dict)


class SimSession:
    def __init__(
        self,
        slots: dict[int, LiveSlot],
        out: SimPort,
        *,
        resend_timeout: float = RosConfig.resend_timeout,  # the config's defaults: one per key
        cmd_vel_timeout: float = RosConfig.cmd_vel_timeout,
        twist_to_action: Callable[[float, float], int] | None = None,
    ):
        self.slots = {k: SimSlot(k, live) for k, live in slots.items()}
        self.out = out
        self.resend_timeout = float(resend_timeout)
        self.cmd_vel_timeout = float(cmd_vel_timeout)
        self.twist_to_action = twist_to_action

    def _publish(self, s: SimSlot, step: StepMsg, now: float) -> None:
        self.out.publish(s.index, step)
        s.last_step = step
        s.last_pub_time = now
        s.awaiting = step.key

    # -- lockstep ---------------------------------------------------------------------------
    def on_action(self, slot: int, a: ActionMsg, now: float) -> None:
        s = self.slots[slot]
        key = s.live.pending_key
        if key is None or a.episode != key[0]:
            s.not_ours += 1  # an answer for another source's episode (a replay), or a bad uid: not ours
            return
        if s.awaiting == a.key:
            s.awaiting = None
        if s.live.done:
            if a.t > key[1]:
                self.out.reject("not_pending", f"slot {slot}: action for {a.key}, the episode ended at t = {key[1]}")
            return  # the answer to the final step (its value is for the record), or a duplicate
        if a.t < key[1]:
            return  # a duplicate answer to a step already executed
        if a.t > key[1]:
            self.out.reject("not_pending", f"slot {slot}: action for {a.key} but the pending step is {key}")
            return
        try:
            step = s.live.step(a)
        except (StepError, InvalidAction) as exc:
            self.out.reject("invalid_action", f"slot {slot}: {exc}")
            return
        except Exception as exc:  # noqa: BLE001 - a broken env must not take the node down
            self.out.reject("env_error", f"slot {slot}: env.step raised {exc!r}; the episode is abandoned")
            s.live.done = True
            s.awaiting = None
            return
        s.steps += 1
        self._publish(s, step, now)

    def on_reset(self, slot: int, now: float) -> tuple[bool, str]:
        """Start a new episode; ``(True, uid)`` or ``(False, why)``. A running episode is dropped, also
        when the reset fails (the env's state is then unknown: nothing more is stepped or re-sent)."""
        s = self.slots[slot]
        try:
            step = s.live.start()
        except Exception as exc:  # noqa: BLE001 - reported to the caller of the service
            s.live.done = True
            s.awaiting = None
            return False, f"env.reset failed: {exc!r}"
        s.episodes += 1
        s.twist_time = -1e9
        self._publish(s, step, now)
        return True, str(step.episode)

    def resend_due(self, now: float) -> list[int]:
        """Slots whose unanswered step should be re-published now (the caller re-sends the
        encoded messages it keeps); counted as re-sends."""
        due: list[int] = []
        if self.resend_timeout <= 0:
            return due
        for s in self.slots.values():
            if s.awaiting is not None and s.last_step is not None and now - s.last_pub_time > self.resend_timeout:
                s.last_pub_time = now
                s.resends += 1
                due.append(s.index)
        return due

    # -- real time (tele-op) ----------------------------------------------------------------
    def on_twist(self, slot: int, linear: float, angular: float, now: float) -> None:
        if not (np.isfinite(linear) and np.isfinite(angular)):
            self.out.reject("nan", f"slot {slot}: cmd_vel {(linear, angular)} is not finite")
            return
        s = self.slots[slot]
        s.twist = (float(linear), float(angular))
        s.twist_time = now

    def realtime_tick(self, now: float) -> None:
        assert self.twist_to_action is not None, "realtime mode needs twist_to_action"
        for s in self.slots.values():
            key = s.live.pending_key
            if key is None or s.live.done:
                continue
            lin, ang = s.twist if now - s.twist_time <= self.cmd_vel_timeout else (0.0, 0.0)
            action = np.asarray([self.twist_to_action(lin, ang)], dtype=np.float64)
            try:
                step = s.live.step(ActionMsg(key[0], key[1], action, 0.0, float("nan")))
            except Exception as exc:  # noqa: BLE001 - a broken env must not take the node down
                self.out.reject("env_error", f"slot {s.index}: env.step raised {exc!r}; the episode is abandoned")
                s.live.done = True
                continue
            s.steps += 1
            self._publish(s, step, now)
            s.awaiting = None  # nobody answers in real time

    # -- reporting --------------------------------------------------------------------------
    def stats(self, elapsed: float) -> dict:
        steps = sum(s.steps for s in self.slots.values())
        return {
            "slots": ",".join(str(k) for k in self.slots),
            "steps": steps,
            "episodes": sum(s.episodes for s in self.slots.values()),
            "resends": sum(s.resends for s in self.slots.values()),
            "answers_not_ours": sum(s.not_ours for s in self.slots.values()),
            "steps_per_s": steps / max(elapsed, 1e-9),
        }

    def close(self) -> None:
        for s in self.slots.values():
            try:
                s.live.env.close()
            except Exception:  # noqa: BLE001 - closing on shutdown: nothing left to report to
                pass
