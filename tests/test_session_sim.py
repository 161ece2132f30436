"""SimSession without DDS: lockstep answers, resets, re-sends, realtime ticks, a broken env."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from ppod_ros.algo.sources import LiveSlot
from ppod_ros.core.protocol import ActionMsg
from ppod_ros.core.sessions.sim_slots import SimSession
from ppod_ros.envs.toy import Corridor


class Port:
    def __init__(self):
        self.published = []
        self.rejected = []

    def publish(self, slot, step):
        self.published.append((slot, step))

    def reject(self, kind, detail):
        self.rejected.append(kind)


def session(n=1, **kw):
    port = Port()
    slots = {k: LiveSlot(Corridor(), seed=k) for k in range(n)}
    return SimSession(slots, port, **kw), port


def answer(step, a=1, logp=-0.5):
    return ActionMsg(step.episode, step.t, np.array([float(a)]), logp, 0.0)


def test_reset_publishes_s0_and_an_answer_steps_once():
    s, port = session()
    ok, uid = s.on_reset(0, now=0.0)
    assert ok and int(uid) == port.published[-1][1].episode and port.published[-1][1].t == 0
    s0 = port.published[-1][1]
    s.on_action(0, answer(s0, logp=-0.7), now=0.1)
    s1 = port.published[-1][1]
    assert (s1.episode, s1.t) == (s0.episode, 1) and s1.logp == -0.7  # echoes the behaviour log-prob
    s.on_action(0, answer(s0), now=0.2)  # the same answer again: a duplicate, not a second step
    assert len(port.published) == 2 and not port.rejected


def test_answers_for_other_episodes_are_not_ours_and_future_ones_are_rejected():
    s, port = session()
    s.on_reset(0, now=0.0)
    s0 = port.published[-1][1]
    s.on_action(0, ActionMsg(s0.episode + 1, 0, np.array([1.0]), 0.0, 0.0), now=0.1)  # a replay's episode
    assert len(port.published) == 1 and not port.rejected and s.stats(1.0)["answers_not_ours"] == 1
    s.on_action(0, ActionMsg(s0.episode, 5, np.array([1.0]), 0.0, 0.0), now=0.1)
    assert port.rejected == ["not_pending"] and len(port.published) == 1


def test_invalid_action_is_rejected_and_the_step_stays_pending():
    s, port = session()
    s.on_reset(0, now=0.0)
    s0 = port.published[-1][1]
    s.on_action(0, answer(s0, a=99), now=0.1)
    assert port.rejected == ["invalid_action"] and len(port.published) == 1
    s.on_action(0, answer(s0, a=1), now=0.2)
    assert port.published[-1][1].t == 1


def test_resend_after_timeout_counts_and_stops_once_answered():
    s, port = session(resend_timeout=2.0)
    s.on_reset(0, now=0.0)
    assert s.resend_due(1.9) == []
    assert s.resend_due(2.1) == [0] and s.resend_due(2.2) == []  # the clock restarts at a re-send
    s.on_action(0, answer(port.published[-1][1]), now=2.3)
    s.on_action(0, answer(port.published[-1][1]), now=2.4)
    assert s.resend_due(100.0) == [0]  # the newest step is unanswered again
    assert s.stats(10.0)["resends"] == 2


def test_no_resend_when_disabled():
    s, _ = session(resend_timeout=0.0)
    s.on_reset(0, now=0.0)
    assert s.resend_due(1e6) == []


def test_episode_end_then_the_final_answer_is_only_for_the_record():
    s, port = session()
    s.on_reset(0, now=0.0)
    step = port.published[-1][1]
    while not step.done:  # action 1 walks right: the corridor ends by success or time limit
        s.on_action(0, answer(step, a=1), now=0.0)
        step = port.published[-1][1]
    n = len(port.published)
    s.on_action(0, answer(step), now=0.0)  # the answer to the final step: no step follows
    assert len(port.published) == n and not port.rejected
    s.on_action(0, ActionMsg(step.episode, step.t + 1, np.array([1.0]), 0.0, 0.0), now=0.0)
    assert port.rejected == ["not_pending"]


def test_realtime_steps_on_the_latest_twist_and_falls_back_to_none():
    calls = []

    def to_action(lin, ang):
        calls.append((lin, ang))
        return 1 if lin > 0 else 0

    s, port = session(cmd_vel_timeout=0.5, twist_to_action=to_action)
    s.on_reset(0, now=0.0)
    s.on_twist(0, 1.0, 0.0, now=0.0)
    s.realtime_tick(now=0.1)
    assert port.published[-1][1].t == 1 and port.published[-1][1].logp == 0.0 and calls[-1] == (1.0, 0.0)
    s.realtime_tick(now=1.0)  # the command is older than cmd_vel_timeout: "none"
    assert calls[-1] == (0.0, 0.0)
    s.on_twist(0, float("nan"), 0.0, now=1.0)
    assert port.rejected == ["nan"]


def test_a_failing_env_abandons_its_episode_and_keeps_running():
    s, port = session()
    s.on_reset(0, now=0.0)
    live = s.slots[0].live

    def boom(_):
        raise RuntimeError("physics exploded")

    live.env.step = boom
    s.on_action(0, answer(port.published[-1][1]), now=0.1)
    assert port.rejected == ["env_error"] and live.done
    live.env = Corridor()
    ok, _ = s.on_reset(0, now=0.2)  # the next reset starts over
    assert ok and port.published[-1][1].t == 0


def test_a_failed_reset_still_drops_the_running_episode():
    """The caller asked for a new episode: the old one is over even when ``env.reset`` fails (the env
    state is unknown): its step is no longer re-sent and an answer to it steps nothing."""
    s, port = session(resend_timeout=1.0)
    s.on_reset(0, now=0.0)
    s0 = port.published[-1][1]
    live = s.slots[0].live

    def boom(**_):
        raise RuntimeError("no GL context")

    live.env.reset = boom
    ok, why = s.on_reset(0, now=0.5)
    assert not ok and "no GL context" in why
    assert s.resend_due(now=5.0) == []  # the dropped episode's step is not re-sent
    s.on_action(0, answer(s0), now=5.1)  # a late answer to the dropped episode
    assert len(port.published) == 1 and s.stats(6.0)["steps"] == 0
    del live.env.reset  # the env recovers: the next reset starts over
    ok, _ = s.on_reset(0, now=6.0)
    assert ok and port.published[-1][1].t == 0


def test_module_imports_no_ros():
    code = "import sys, ppod_ros.core.sessions.sim_slots; print(any(m.startswith('rclpy') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("n", [3])
def test_slots_are_independent(n):
    s, port = session(n)
    for k in range(n):
        s.on_reset(k, now=0.0)
    first = {k: st for k, st in port.published}
    s.on_action(1, answer(first[1]), now=0.1)
    assert [k for k, _ in port.published].count(1) == 2 and [k for k, _ in port.published].count(0) == 1


def test_an_action_less_answer_cannot_be_executed_but_ends_nothing():
    s, port = session()
    s.on_reset(0, now=0.0)
    s0 = port.published[-1][1]
    s.on_action(0, ActionMsg(s0.episode, 0, np.zeros(0), 0.0, 0.0), now=0.1)
    assert port.rejected == ["invalid_action"] and len(port.published) == 1
    s.on_action(0, answer(s0), now=0.2)  # the real answer still steps
    assert port.published[-1][1].t == 1
