"""The capture state machine of ``ppod demos record`` (:class:`CaptureSession`) without DDS: a fake
port stands in for the rclpy node, time is passed in, episodes are written to ``tmp_path``."""

from __future__ import annotations

import numpy as np
import pytest

from ppod_ros.core.protocol import StepMsg
from ppod_ros.core.sessions.capture import PAUSE, RECORDING, RESETTING, WAITING_SIM, CaptureSession, DemoWriter
from ppod_ros.io.bags import read_episode

RESET = "env0/reset"


class FakePort:
    """Records what the session asks of the transport; ``ready`` is the reset service's readiness."""

    def __init__(self, ready: bool = True):
        self.ready = ready
        self.twists: list[tuple[float, float]] = []
        self.resets = 0
        self.lines: list[str] = []

    def publish_twist(self, linear: float, angular: float) -> None:
        self.twists.append((linear, angular))

    def request_reset(self) -> bool:
        if not self.ready:
            return False
        self.resets += 1
        return True

    def log(self, text: str) -> None:
        self.lines.append(text)

    def said(self, fragment: str) -> bool:
        return any(fragment in line for line in self.lines)


def episode(uid: int, length: int = 3, ret: float = 1.0, mark: float = 0.0) -> list[StepMsg]:
    """Steps ``t = 0 .. length`` of episode ``uid``; the last one terminal with reward ``ret``.
    ``obs`` encodes ``(uid, t, mark)`` so that the recorded observations show which sends were kept."""
    out = []
    for t in range(length + 1):
        out.append(
            StepMsg(
                episode=uid,
                t=t,
                obs=np.array([uid, t, mark], dtype=np.float32),
                reward=ret if t == length else 0.0,
                terminated=t == length,
                action=None if t == 0 else np.array([float(t % 3)]),
            )
        )
    return out


def make(tmp_path, port=None, **kw) -> tuple[CaptureSession, FakePort, DemoWriter]:
    port = port or FakePort()
    writer = DemoWriter(tmp_path / "out", "toy", meta={"env_id": "Toy-v0"})
    kw.setdefault("reset_name", RESET)
    return CaptureSession(writer, port, **kw), port, writer


def started(session: CaptureSession, uid: int, now: float = 0.0, timeout: float = 0.0) -> None:
    """start, the first reset request, its answer with ``uid``."""
    session.start(now, timeout)
    assert session.tick(now) is None
    assert session.state == RESETTING
    session.on_reset_answer(True, str(uid), now)
    assert session.state == RECORDING and session.uid == uid


def feed(session: CaptureSession, steps, now: float = 0.0) -> None:
    for s in steps:
        session.on_step(s, now)


def test_reset_then_an_episode_is_written(tmp_path):
    session, port, writer = make(tmp_path)
    session.start(0.0)
    assert port.lines == [f"waiting for {RESET} ..."] and session.state == WAITING_SIM
    assert session.tick(0.05) is None and port.resets == 1 and session.state == RESETTING
    session.on_reset_answer(True, "7", 0.1)
    assert port.said("episode 1 started (uid 7)")
    steps = episode(7, length=4)
    feed(session, steps, 0.2)
    assert session.state == PAUSE and len(writer.kept) == 1
    assert port.twists[-1] == (0.0, 0.0)  # the robot is stopped at the end of an episode
    assert session.tick(0.3) == 0 and session.tick(5.0) == 0
    assert port.resets == 1  # n = 1: no further episode is started
    path = writer.kept[0]
    assert path == tmp_path / "out" / "demo_000.mcap" and port.said(f"-> {path}  [1/1]")
    back = read_episode(path, expect_task="toy")
    assert back.success and back.meta["source"] == "teleop" and back.meta["env_id"] == "Toy-v0"
    assert np.array_equal(back.obs, np.stack([s.obs for s in steps]))
    assert np.array_equal(back.actions[:, 0], [s.action[0] for s in steps[1:]])


def test_steps_before_the_reset_answer_are_stashed_and_used(tmp_path):
    session, port, writer = make(tmp_path)
    session.start(0.0)
    session.tick(0.0)
    steps = episode(7, length=3)
    # the new episode's first steps, out of order, and a step of another episode, before the answer
    feed(session, [steps[1], episode(3)[0], steps[0]], 0.1)
    assert writer.recorder.t == -1 and len(session.stash) == 3
    session.on_reset_answer(True, "7", 0.2)
    assert session.stash == [] and writer.recorder.uid == 7 and writer.recorder.t == 1
    assert session.last_t == 1
    feed(session, steps[2:], 0.3)
    back = read_episode(writer.kept[0])
    assert np.array_equal(back.obs, np.stack([s.obs for s in steps]))


def test_re_sent_steps_are_ignored_and_do_not_keep_the_episode_alive(tmp_path):
    session, port, writer = make(tmp_path)
    started(session, 7, now=0.0, timeout=5.0)
    steps = episode(7, length=3)
    feed(session, steps[:2], 1.0)
    resent = episode(7, length=3, mark=9.0)  # same keys, other content: must not be recorded
    session.on_step(resent[1], 4.0)
    session.on_step(resent[0], 5.5)
    assert writer.recorder.t == 1 and session.last_heard == 1.0
    assert session.tick(5.9) is None
    assert session.tick(6.1) == 1  # 5 s since the last step that made progress
    assert port.said("error: no step from the simulator for 5 s in episode 7 (is sim_node in ros.mode realtime?)")
    assert writer.kept == [] and not (tmp_path / "out").exists()


def test_a_re_sent_step_does_not_enter_the_episode(tmp_path):
    session, port, writer = make(tmp_path)
    started(session, 7)
    steps = episode(7, length=3)
    resent = episode(7, length=3, mark=9.0)
    feed(session, [steps[0], steps[1], resent[1], steps[2], resent[2], resent[0], steps[3]])
    back = read_episode(writer.kept[0])
    assert np.array_equal(back.obs, np.stack([s.obs for s in steps]))  # mark 0 everywhere


def test_steps_of_another_episode_are_ignored(tmp_path):
    session, port, writer = make(tmp_path)
    feed(session, episode(5))  # waiting for the simulator: nothing is recorded
    started(session, 7)
    feed(session, episode(6))  # a complete episode this recorder did not start
    assert writer.finished == 0 and not writer.recorder.active and session.state == RECORDING
    feed(session, episode(7, length=2))
    assert writer.finished == 1 and read_episode(writer.kept[0]).meta["episode_uid"] == 7


def test_pause_then_next_reset_until_n_episodes_are_kept(tmp_path):
    session, port, writer = make(tmp_path, n=2, pause=1.0)
    started(session, 7, now=0.0)
    feed(session, episode(7), 1.0)
    assert session.state == PAUSE and session.next_reset_at == 2.0
    assert session.tick(1.5) is None and port.resets == 1  # still pausing
    assert session.tick(2.0) is None and port.resets == 2 and session.state == RESETTING
    session.on_reset_answer(True, "8", 2.1)
    assert port.said("episode 2 started (uid 8)")
    feed(session, episode(8, ret=0.0), 2.5)  # a failure: not kept, another episode follows
    assert port.said("failure not kept") and len(writer.kept) == 1 and session.state == PAUSE
    assert session.tick(3.5) is None and port.resets == 3
    session.on_reset_answer(True, "9", 3.6)
    assert port.said("episode 3 started (uid 9)")
    feed(session, episode(9), 4.0)
    assert session.tick(4.1) == 0
    assert session.tick(10.0) == 0 and port.resets == 3
    assert [p.name for p in writer.kept] == ["demo_000.mcap", "demo_001.mcap"]
    assert [read_episode(p).meta["episode_uid"] for p in writer.kept] == [7, 9]
    assert writer.finished == 3 and writer.successes == 2 and port.said("[2/2]")


def test_no_simulator_times_out_with_code_2(tmp_path):
    session, port, writer = make(tmp_path, port=FakePort(ready=False))
    session.start(10.0, timeout=2.0)
    assert session.tick(11.0) is None and session.tick(12.0) is None
    assert session.tick(12.1) == 2
    assert port.lines[-1] == (
        f"no simulator answers {RESET} after 2 s (is sim_node running with ros.mode realtime, on this ROS_DOMAIN_ID?)"
    )
    n_lines = len(port.lines)
    assert session.tick(13.0) == 2 and len(port.lines) == n_lines  # decided once, logged once
    assert port.resets == 0 and session.state == WAITING_SIM


def test_no_timeout_waits_forever(tmp_path):
    session, port, writer = make(tmp_path, port=FakePort(ready=False))
    session.start(0.0, timeout=0.0)
    assert session.tick(1e6) is None
    port.ready = True
    assert session.tick(1e6 + 1) is None and port.resets == 1


def test_unanswered_reset_times_out_with_code_1(tmp_path):
    session, port, writer = make(tmp_path)
    session.start(0.0, timeout=3.0)
    assert session.tick(1.0) is None and session.state == RESETTING
    assert session.tick(3.9) is None
    assert session.tick(4.1) == 1 and port.lines[-1] == f"error: {RESET} did not answer within 3 s"
    session.on_reset_answer(True, "7", 4.2)  # too late: ignored
    assert session.state == RESETTING and writer.recorder.uid is None


def test_stalled_episode_times_out_with_code_1(tmp_path):
    session, port, writer = make(tmp_path)
    started(session, 7, now=0.0, timeout=2.0)
    assert session.tick(1.9) is None  # the answer counts as heard
    feed(session, episode(7)[:2], 1.9)
    assert session.tick(3.8) is None
    assert session.tick(4.0) == 1
    assert port.lines[-1] == (
        "error: no step from the simulator for 2 s in episode 7 "
        "(is sim_node in ros.mode realtime?): the partial episode is dropped"
    )
    assert writer.kept == []


def test_a_lost_reset_answer_is_asked_for_again_with_a_doubling_wait(tmp_path):
    """A new client's first answers are lost until the simulator has matched its response reader:
    the request goes out again (the transport then drops the earlier one's answer)."""
    from ppod_ros.core.sessions.capture import RESET_RETRY_FIRST, RESET_RETRY_MAX, STASH_LIMIT

    session, port, writer = make(tmp_path)
    session.start(0.0, timeout=30.0)
    session.tick(0.0)
    assert port.resets == 1
    session.tick(RESET_RETRY_FIRST - 0.01)
    assert port.resets == 1
    t, sent = 0.0, [0.0]
    while t < 20.0:
        t = round(t + 0.01, 2)
        session.tick(t)
        if port.resets > len(sent):
            sent.append(t)
    waits = [round(b - a, 1) for a, b in zip(sent, sent[1:])]
    assert waits[:3] == [RESET_RETRY_FIRST * 2**i for i in range(3)] and set(waits[3:]) == {RESET_RETRY_MAX}
    for step in (e for k in range(300) for e in episode(100 + k, length=1)):
        session.on_step(step, t)
    assert [m.episode for m in session.stash] == [396, 396, 397, 397, 398, 398, 399, 399]  # the last four
    feed(session, episode(9, length=STASH_LIMIT + 10), t)
    nine = [m for m in session.stash if m.episode == 9]
    assert len(nine) == STASH_LIMIT and nine[0].t == 0  # its first steps, bounded
    session.stash = [m for m in session.stash if m.episode != 9 or m.t < 3]  # recorded below: t 0-2
    session.on_reset_answer(True, "9", t)  # the latest request's answer: its episode is recorded
    assert session.state == RECORDING and session.last_t == 2


def test_failed_reset_answer_is_an_error(tmp_path):
    session, port, writer = make(tmp_path)
    session.start(0.0)
    session.tick(0.0)
    session.on_reset_answer(False, "slot 0 is busy", 0.1)
    assert session.tick(0.2) == 1
    assert port.lines[-1] == "error: the simulator could not start an episode: slot 0 is busy"
    assert session.state != RECORDING and port.resets == 1


@pytest.mark.parametrize("answer", ["not a uid", None])
def test_a_broken_reset_answer_or_call_is_an_error(tmp_path, answer):
    session, port, writer = make(tmp_path, slot=3)
    session.start(0.0)
    session.tick(0.0)
    if answer is None:
        session.on_reset_error(TimeoutError("gone"), 0.1)
    else:
        session.on_reset_answer(True, answer, 0.1)
    assert session.tick(0.2) == 1
    assert port.lines[-1].startswith("error: reset of slot 3 failed: ")
    assert ("ValueError" if answer else "TimeoutError('gone')") in port.lines[-1]


def test_service_gone_between_episodes_is_retried_then_times_out(tmp_path):
    session, port, writer = make(tmp_path, n=2, pause=0.5)
    started(session, 7, now=0.0, timeout=3.0)
    feed(session, episode(7), 1.0)
    port.ready = False
    assert session.tick(1.5) is None and session.state == RESETTING and not session.reset_sent
    port.ready = True
    assert session.tick(2.0) is None and session.reset_sent and port.resets == 2
    session.on_reset_answer(True, "8", 2.1)
    assert session.state == RECORDING
    # and a service that stays away: the reset timeout, counted from when the reset was due
    session2, port2, _ = make(tmp_path / "b", n=2, pause=0.5)
    started(session2, 7, now=0.0, timeout=3.0)
    feed(session2, episode(7), 1.0)
    port2.ready = False
    assert session2.tick(1.5) is None and session2.tick(4.4) is None
    assert session2.tick(4.6) == 1 and port2.lines[-1] == f"error: {RESET} did not answer within 3 s"


def test_keyboard_holds_the_command_and_quits(tmp_path):
    typed = ["", "i", "", "xj", "q"]
    session, port, writer = make(tmp_path, keys=lambda: typed.pop(0), speed=0.5, turn=2.0)
    session.start(0.0)
    assert session.tick(0.0) is None and port.twists == []  # not recording yet: nothing published
    session.on_reset_answer(True, "7", 0.1)
    feed(session, episode(7, length=5)[:3], 0.2)
    assert session.tick(0.3) is None and port.twists[-1] == (0.5, 0.0)  # i: forward
    assert session.tick(0.4) is None and port.twists[-1] == (0.5, 0.0)  # held
    assert session.tick(0.5) is None and port.twists[-1] == (0.0, 2.0)  # x ignored, j: turn left
    assert session.tick(0.6) == 0 and session.quit
    assert port.lines[-1] == "quit: the partial episode (2 steps) is dropped"
    assert writer.kept == []


class FakeShadow:
    """Answers each step with a twist naming its t; can be told to disagree at some t."""

    def __init__(self, seed: int | None = 42, fail_at: int | None = None):
        self.episode_seed = seed
        self.fail_at = fail_at
        self.seen: list[tuple[int, int]] = []

    def on_step(self, msg: StepMsg) -> tuple[float, float] | None:
        if msg.t == self.fail_at:
            raise RuntimeError(f"the shadow env's observation differs at {msg.key}")
        self.seen.append(msg.key)
        return None if msg.done else (1.0, float(msg.t))


def test_shadow_teleop_drives_and_seeds_the_episode(tmp_path):
    shadow = FakeShadow(seed=42)
    session, port, writer = make(tmp_path, n=2, pause=0.0, shadow=shadow)
    started(session, 7)
    feed(session, episode(7, length=3))
    assert shadow.seen == [(7, 0), (7, 1), (7, 2), (7, 3)]
    assert port.twists == [(1.0, 0.0), (1.0, 1.0), (1.0, 2.0), (0.0, 0.0)]
    assert read_episode(writer.kept[0]).meta["seed"] == 42
    shadow.episode_seed = None  # a later reset continues the env's RNG: no seed to record
    assert session.tick(0.0) is None
    session.on_reset_answer(True, "8", 0.0)
    feed(session, episode(8, length=2))
    assert "seed" not in read_episode(writer.kept[1]).meta


def test_shadow_disagreement_is_an_error_and_stops_recording(tmp_path):
    shadow = FakeShadow(fail_at=2)
    session, port, writer = make(tmp_path, shadow=shadow)
    started(session, 7)
    feed(session, episode(7, length=4))
    assert shadow.seen == [(7, 0), (7, 1)] and writer.recorder.t == 1
    session.on_malformed("bad obs")
    assert session.tick(0.1) == 1
    assert port.lines[-2:] == [
        "1 malformed message(s) dropped, the last: bad obs",
        "error: the shadow env's observation differs at (7, 2)",
    ]
    assert writer.kept == []


def test_tick_before_start_is_refused(tmp_path):
    session, _, _ = make(tmp_path)
    with pytest.raises(RuntimeError, match="before start"):
        session.tick(0.0)


def test_the_session_module_needs_no_ros():
    import subprocess
    import sys

    code = (
        "import sys, ppod_ros.core.sessions.capture; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'geometry_msgs', 'std_srvs') "
        "or m.startswith(('ppod_ros.ros', 'ppod_ros.tools'))]; print(bad); sys.exit(bool(bad))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
