"""``ppod view``'s page model without DDS or a browser: badges from the replay session's own stats,
curves, tiles, the tele-op gate under floods and bad input, and capture (start / stop / keep /
discard) through the real CaptureSession and DemoWriter with a fake port."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from ppod_ros.algo.replay import ReplayStore
from ppod_ros.algo.sources import Coordinator
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode
from ppod_ros.core.protocol import ActionMsg, StepMsg
from ppod_ros.core.sessions.capture import CaptureSession
from ppod_ros.core.sessions.replay_slots import ReplaySession
from ppod_ros.io.bags import read_episode
from ppod_ros.tools.view.model import (
    IDLE,
    REVIEW,
    RUNNING,
    CaptureController,
    Curves,
    StackStatus,
    Teleop,
    Tiles,
    ViewModel,
    parse_badges,
)

# -- badges: the replay node's /diagnostics fields ---------------------------------------------------


class _Port:
    def __init__(self):
        self.resets: list[int] = []

    def publish_step(self, slot, step): ...

    def request_reset(self, slot):
        self.resets.append(slot)
        return True

    def cancel_reset(self, slot): ...

    def clear_pending(self, slot): ...

    def reject(self, kind, detail): ...

    def log(self, level, text): ...


def _demo(T: int = 3) -> Episode:
    r = np.zeros(T)
    r[-1] = 1.0
    term = np.zeros(T, bool)
    term[-1] = True
    return Episode(
        obs=np.zeros((T + 1, 3), np.float32),
        actions=np.ones((T, 1)),
        rewards=r,
        terminated=term,
        truncated=np.zeros(T, bool),
        logps=np.zeros(T),
        values=np.zeros(T + 1),
        meta={"task": "unit"},
    )


def _as_diagnostics(stats: dict) -> dict[str, str]:
    """What ``diagnostic_array`` makes of a stats dict: every value a string."""
    return {k: f"{v:.6g}" if isinstance(v, float) else str(v) for k, v in stats.items()}


def test_badges_follow_the_replay_session_from_live_to_a_replay():
    store = ReplayStore(ReplayConfig(rho=0.0, phi=0.0, dv_capacity=4, dr_capacity=5), seed=0)
    store.add_demo(_demo())
    coord = Coordinator(store, 2, seed=0, record=True)
    sess = ReplaySession(2, coord, _Port(), lost_timeout=15, slot_timeout=60, resend_timeout=2, now=0.0)
    before = parse_badges(_as_diagnostics(sess.stats()))
    assert before[0].label == "—" and before[0].episode is None and before[0].t == -1

    sess.learner_present(True)
    sess.tick(1.0)
    sess.on_reset_answer(0, True, "777", 1.0)
    sess.on_step(0, StepMsg(episode=777, t=0, obs=np.zeros(3, np.float32)), 1.1)
    live = parse_badges(_as_diagnostics(sess.stats()))
    assert (live[0].source, live[0].label, live[0].episode, live[0].t) == ("live", "live", 777, 0)

    # the schedule now says "always D_R": the next episode of slot 0 is a replay of the demo
    store.schedule.rho = 1.0
    sess.on_step(0, StepMsg(episode=777, t=1, obs=np.zeros(3, np.float32), terminated=True), 1.2)
    sess.on_action(0, ActionMsg(777, 0, np.array([1.0]), 0.0, 0.1), 1.2)
    sess.on_action(0, ActionMsg(777, 1, np.array([1.0]), 0.0, 0.2), 1.3)
    replay = parse_badges(_as_diagnostics(sess.stats()))[0]
    assert sess.state(0) == "replay"
    assert replay.source == "dr" and replay.label == "D_R" and replay.state == "replay"
    assert replay.episode == sess.uid(0) and replay.episode != 777 and replay.t == 0


def test_parse_badges_ignores_garbage():
    b = parse_badges({"slotX/state": "live", "slot3/state": "replay", "slot3/source": "dv", "slot3/episode": "x"})
    assert list(b) == [3] and b[3].label == "D_V" and b[3].episode is None and b[3].t == -1


def test_stack_status_schedule_curves_and_priorities():
    st = StackStatus(Curves(maxlen=3))
    replay = {"rho": "0.1", "phi": "0.3", "dr_size": "2", "dv_size": "5", "success_rate": "0.25"}
    replay["dv_priorities"] = json.dumps([0.5, None, 1.5])
    replay["mean_return"] = "nan"
    st.on_status("ppod/replay_node", "rho 0.1", replay, now=1.0, wall=100.0)
    st.on_status("ppod/learner_node", "", {"frames": "64", "fps": "120.5", "loss/value": "0.2"}, 1.5, 100.5)
    st.on_status("ppod/sim_node", "", {"steps_per_s": "300", "steps": "10"}, 1.6, 100.6)
    snap = st.snapshot(2.0)
    assert snap["schedule"]["rho"] == 0.1 and snap["schedule"]["mean_return"] is None
    assert snap["dv_priorities"] == [0.5, None, 1.5]
    assert {d["role"] for d in snap["nodes"].values()} == {"replay", "learner", "sim"}
    assert snap["learner"] == {"frames": 64.0, "fps": 120.5}
    curves = st.curves.since(-1)
    assert "mean_return" not in curves  # a NaN is no point
    assert curves["fps"] == [[100.5], [120.5]] and curves["loss/value"] == [[100.5], [0.2]]
    cursor = st.curves.counter
    assert st.curves.since(cursor) == {}
    for i in range(5):
        st.on_status("ppod/learner_node", "", {"frames": "1", "fps": str(i)}, 3.0 + i, 200.0 + i)
    assert st.curves.since(cursor)["fps"] == [[202.0, 203.0, 204.0], [2.0, 3.0, 4.0]]  # bounded: the newest 3


# -- tiles ------------------------------------------------------------------------------------------------
def test_tiles_encode_each_frame_once_and_reject_bad_ones():
    tiles = Tiles(max_slots=4, max_hz=10.0)
    img = np.zeros((8, 6, 3), np.uint8)
    img[:, :, 0] = 200
    assert tiles.on_image(1, 42, 7, 8, 6, "rgb8", img.tobytes(), now=1.0)
    seq, uid, t, jpeg = tiles.jpeg(1)
    assert (seq, uid, t) == (1, 42, 7) and jpeg[:2] == b"\xff\xd8"
    assert tiles.jpeg(1)[3] is jpeg  # cached until the next frame
    assert not tiles.on_image(1, 42, 8, 8, 6, "bgr8", img.tobytes(), 1.1)
    assert not tiles.on_image(1, 42, 8, 9, 6, "rgb8", img.tobytes(), 1.1)
    assert not tiles.on_image(9, 42, 8, 8, 6, "rgb8", img.tobytes(), 1.1)  # unknown slot
    assert tiles.rejected == 3 and tiles.jpeg(0) is None
    assert tiles.due(1, 2.0) and not tiles.due(1, 2.05) and tiles.due(1, 2.1)  # at most 10 per second
    assert tiles.on_state(2, 5, 3, [1.0, float("nan")], 2.0)
    snap = tiles.snapshot(2.5)
    assert snap[2]["states"] == [[1.0, None]] and snap[1]["age"] == 1.5


def test_camera_auto_shows_the_preview_live_and_image_raw_during_a_replay():
    m = ViewModel()
    cam = m.camera
    assert cam.wants_raw(0, 0.0) and cam.shows(0, "camera/image_raw", 0.0)  # no preview yet
    assert cam.shows(0, "camera/preview", 0.1)
    assert not cam.shows(0, "camera/image_raw", 0.2)  # live, with a fresh preview: the preview...
    assert not cam.wants_raw(0, 0.2)  # ...and no subscription to the training topic at all
    m.status.on_status("ppod/replay_node", "", {"rho": "1", "dr_size": "1", "slot0/state": "replay"}, 0.3, 0.3)
    assert not cam.shows(0, "camera/preview", 0.4)  # the sim's preview shows its last live frame
    assert cam.wants_raw(0, 0.4) and cam.shows(0, "camera/image_raw", 0.4)  # the replayed episode
    m.status.on_status("ppod/replay_node", "", {"rho": "1", "dr_size": "1", "slot0/state": "live"}, 0.5, 0.5)
    assert not cam.shows(0, "camera/image_raw", 0.6) and cam.shows(0, "camera/preview", 0.6)
    assert not cam.wants_raw(0, 0.6)
    assert cam.wants_raw(0, 0.6 + 1.5) and cam.shows(0, "camera/image_raw", 0.6 + 1.5)  # the preview stopped
    cam.mode = "preview"
    assert not cam.wants_raw(0, 5.0) and cam.shows(0, "camera/preview", 3.0) and cam.shows(0, "state", 3.0)
    cam.mode = "raw"
    assert cam.wants_raw(0, 5.0)


# -- tele-op ----------------------------------------------------------------------------------------------
def test_teleop_keys_map_like_demos_record_and_hold():
    tel = Teleop(rate_hz=10.0, max_hz=30.0, speed=0.5, turn=2.0)
    tel.drivable = {0}
    assert tel.key(1, 0, "i", 0.0) is None
    assert tel.due(0.0) == [(0, 0.5, 0.0)]
    assert tel.due(0.05) == []  # unchanged and not yet due again
    assert tel.due(0.11) == [(0, 0.5, 0.0)]  # the held command, re-sent (the sim drops stale ones)
    assert tel.key(1, 0, "m", 0.2) is None
    assert tel.due(0.2) == [(0, -0.5, -2.0)]  # teleop_twist_keyboard: m is back with a negative turn
    assert "not drivable" in tel.key(1, 5, "i", 0.2)  # an unknown slot
    assert "not bound" in tel.key(1, 0, "z", 0.2) and "not bound" in tel.key(1, 0, "ii", 0.2)
    assert tel.keys_rejected == 3


def test_teleop_flood_is_rate_limited_and_a_closed_page_stops_the_robot():
    tel = Teleop(rate_hz=10.0, max_hz=30.0)
    tel.drivable = {0, 1}
    published = []
    now = 0.0
    for i in range(20000):  # a flood of key events over one second, polled at 100 Hz
        tel.key(1, i % 2, "ij"[i % 2], now)
        if i % 200 == 0:
            published += tel.due(now)
            now += 0.01
    assert published and len(published) <= 2 * (30 + 1)
    assert tel.driver(0) == 1
    tel.release(1)
    assert tel.driver(0) is None
    stops = tel.due(now + 0.5)
    assert sorted(stops) == [(0, 0.0, 0.0), (1, 0.0, 0.0)]
    assert tel.due(now + 5.0) == []  # one stop, then silence until a new key


def test_teleop_forgets_the_command_of_a_slot_whose_simulator_went_away():
    tel = Teleop()
    tel.set_drivable({0})
    assert tel.key(1, 0, "i", 0.0) is None and tel.due(0.0) == [(0, 1.0, 0.0)]
    tel.set_drivable(set())  # the simulator stopped
    tel.set_drivable({0})  # ...and a new one came back
    assert tel.due(1.0) == [] and tel.driver(0) is None


def test_teleop_twist_is_clipped_and_checked():
    tel = Teleop(speed=1.0, turn=1.0)
    tel.drivable = {2}
    assert tel.twist(7, 2, 5.0, -3.0, 0.0) is None and tel.due(0.0) == [(2, 1.0, -1.0)]
    assert tel.twist(7, 2, float("nan"), 0.0, 0.0) == "a twist must be finite"
    assert "not drivable" in tel.twist(7, 3, 0.1, 0.1, 0.0)


def test_a_held_command_stops_when_its_page_or_foxglove_client_falls_silent():
    """A connection that dies without a close, or Foxglove's Teleop panel whose button was let go
    (it stops publishing, sends no zero twist): the robot stops within the hold timeout (a page
    beats every 250 ms; the panel re-sends at 1 Hz by default, so a twist holds longer)."""
    tel = Teleop(rate_hz=10.0, hold_timeout=1.5, twist_hold_timeout=3.0)
    tel.drivable = {0, 1}
    assert tel.key(1, 0, "i", 0.0) is None and tel.twist(9, 1, 0.5, 0.0, 0.0) is None
    assert sorted(tel.due(0.0)) == [(0, 1.0, 0.0), (1, 0.5, 0.0)]
    for t in np.arange(0.25, 4.01, 0.25):  # page 1 keeps its heartbeat; client 9 went quiet at 0
        tel.heard(1, float(t))
        tel.due(float(t))
        assert tel.driver(1) == (9 if t <= 3.0 else None), t
    assert tel.driver(0) == 1 and tel.due(4.2) == [(0, 1.0, 0.0)]  # still heard: it still drives
    assert tel.due(5.6) == [(0, 0.0, 0.0)] and tel.driver(0) is None  # silent since 4.0: one stop
    assert tel.due(7.0) == []
    with pytest.raises(ValueError, match="rates must be > 0"):
        Teleop(rate_hz=0.0)


def test_the_pages_heartbeat_keeps_a_command_and_silence_stops_it():
    m = ViewModel()
    m.teleop.drivable = {0}
    assert m.command(1, {"type": "key", "slot": 0, "key": "i"}, 0.0) is None
    for t in (0.5, 1.0, 1.5, 2.0):
        assert m.command(1, {"type": "alive"}, t) is None
    assert m.tick(2.2) == [(0, 1.0, 0.0)] and m.teleop.driver(0) == 1
    assert m.tick(3.6) == [(0, 0.0, 0.0)] and m.teleop.driver(0) is None  # 1.6 s without a word


def test_model_commands_never_raise_on_bad_input():
    m = ViewModel()
    m.teleop.drivable = {0}
    for bad in (None, [], "x", {"type": "key"}, {"type": "key", "slot": "a", "key": "i"}, {"type": "nope"}):
        ans = m.command(1, bad, 0.0)
        assert ans is not None and ans["type"] == "error"
    assert m.command(1, {"type": "probe", "topic": "no-slash"}, 0.0)["type"] == "error"
    assert m.command(1, {"type": "probe", "topic": "/env0/step"}, 0.0) is None and m.graph.probe == "/env0/step"
    assert m.command(1, {"type": "capture", "action": "start", "slot": 0}, 0.0)["text"].startswith("capture needs")
    assert m.command(1, {"type": "key", "slot": 0, "key": "i"}, 0.0) is None
    assert m.tick(0.0) == [(0, 1.0, 0.0)]
    msg, cursor = m.snapshot(0.0, -1)
    json.dumps(msg)  # the state message is valid JSON
    assert msg["teleop"]["drivers"] == {0: 1} and cursor == 0


# -- capture ------------------------------------------------------------------------------------------------
class _CapturePort:
    def __init__(self):
        self.twists: list[tuple[float, float]] = []
        self.resets = 0
        self.lines: list[str] = []

    def publish_twist(self, linear, angular):
        self.twists.append((linear, angular))

    def request_reset(self):
        self.resets += 1
        return True

    def log(self, text):
        self.lines.append(text)


class _Runner:
    """A CaptureSession on a fake port: the test plays the simulator."""

    def __init__(self, writer, slot, keys):
        self.port = _CapturePort()
        self.capture = CaptureSession(writer, self.port, n=1, pause=0.0, slot=slot, keys=keys)
        self.closed = False

    def spin(self): ...

    def close(self):
        self.closed = True


def _episode(uid: int, length: int, ret: float) -> list[StepMsg]:
    return [
        StepMsg(
            episode=uid,
            t=t,
            obs=np.full(4, t, np.float32),
            reward=ret if t == length else 0.0,
            terminated=t == length,
            action=None if t == 0 else np.array([float(t % 9)]),
        )
        for t in range(length + 1)
    ]


def _controller(tmp_path):
    runners: list[_Runner] = []

    def factory(writer, slot, keys):
        runners.append(_Runner(writer, slot, keys))
        return runners[-1]

    ctl = CaptureController(tmp_path / "demos", factory, "toy", meta={"env_id": "Toy-v0"}, timeout=30.0)
    return ctl, runners


def _record(ctl, runners, uid, length, ret, now=0.0):
    assert ctl.start(0, now) is None and ctl.state == RUNNING
    r = runners[-1]
    ctl.tick(now)
    assert r.port.resets == 1
    r.capture.on_reset_answer(True, str(uid), now)
    ctl.key("i")
    ctl.tick(now + 0.05)
    assert r.port.twists[-1] == (1.0, 0.0)  # the page's key, published by the session itself
    for s in _episode(uid, length, ret):
        r.capture.on_step(s, now + 0.1)
    ctl.tick(now + 0.2)
    return r


def test_capture_keep_writes_a_valid_bag_and_never_overwrites(tmp_path):
    ctl, runners = _controller(tmp_path)
    out = tmp_path / "demos"
    out.mkdir()
    (out / "demo_000.mcap").write_bytes(b"someone else's bag")
    r = _record(ctl, runners, uid=11, length=5, ret=1.0)
    assert ctl.state == REVIEW and r.closed
    assert ctl.episode["steps"] == 5 and ctl.episode["success"] is True
    assert ctl.start(0, 1.0).startswith("a capture is review")
    assert ctl.keep() is None and ctl.state == IDLE
    assert (out / "demo_000.mcap").read_bytes() == b"someone else's bag"
    ep = read_episode(out / "demo_001.mcap")
    assert len(ep) == 5 and ep.ret == 1.0 and ep.meta["env_id"] == "Toy-v0" and ep.meta["source"] == "teleop"
    assert not list((out / ".review").iterdir())  # nothing left in review
    assert ctl.kept == [out / "demo_001.mcap"]


def test_capture_refuses_an_out_that_cannot_take_bags_before_driving(tmp_path):
    (tmp_path / "afile").write_text("x")
    runners = []
    ctl = CaptureController(tmp_path / "afile", lambda *a: runners.append(a), "toy", timeout=30.0)
    why = ctl.start(0, 0.0)
    assert why is not None and "cannot write demonstrations" in why and ctl.state == IDLE and not runners


def test_keep_copies_where_the_filesystem_has_no_hard_links(tmp_path, monkeypatch):
    ctl, runners = _controller(tmp_path)
    _record(ctl, runners, uid=21, length=4, ret=1.0)
    staged = ctl.staged
    data = staged.read_bytes()

    def no_links(src, dst):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr("ppod_ros.tools.view.model.os.link", no_links)
    assert ctl.keep() is None and ctl.kept == [tmp_path / "demos" / "demo_000.mcap"]
    assert ctl.kept[0].read_bytes() == data and not staged.exists()
    m = ViewModel(capture=ctl)  # and through the page: an answer, not an exception
    _record(ctl, runners, uid=22, length=4, ret=1.0, now=5.0)

    def disk_full(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("ppod_ros.tools.view.model.shutil.copyfileobj", disk_full)
    ans = m.command(1, {"type": "capture", "action": "keep"}, 6.0)
    assert ans["type"] == "error" and "No space left" in ans["text"] and ctl.state == REVIEW
    assert sorted(p.name for p in (tmp_path / "demos").glob("*.mcap")) == ["demo_000.mcap"]  # no partial copy


def test_capture_discard_and_stop(tmp_path):
    ctl, runners = _controller(tmp_path)
    _record(ctl, runners, uid=12, length=3, ret=0.0)  # a failure is reviewed too
    assert ctl.state == REVIEW and ctl.episode["success"] is False
    staged = ctl.staged
    assert staged.exists() and ctl.discard() is None and not staged.exists() and ctl.state == IDLE
    assert ctl.keep() == "nothing to keep"

    assert ctl.start(0, 2.0) is None
    r = runners[-1]
    ctl.tick(2.0)
    r.capture.on_reset_answer(True, "13", 2.0)
    for s in _episode(13, 8, 1.0)[:4]:  # stopped mid-episode: the partial episode is dropped
        r.capture.on_step(s, 2.1)
    assert ctl.stop() is None
    ctl.tick(2.2)
    assert ctl.state == IDLE and r.closed and any("partial episode" in line for line in r.port.lines)
    assert not list((tmp_path / "demos").glob("*.mcap"))
    assert ctl.stop() == "no capture is running"


def test_capture_from_the_model_suspends_the_teleop_of_its_slot(tmp_path):
    ctl, runners = _controller(tmp_path)
    m = ViewModel(capture=ctl)
    assert "not a realtime" in m.command(1, {"type": "capture", "action": "start", "slot": 0}, 0.0)["text"]
    m.teleop.drivable = {0}
    assert m.command(1, {"type": "key", "slot": 0, "key": "i"}, 0.0) is None  # driving forward...
    assert m.tick(0.0) == [(0, 1.0, 0.0)]
    assert m.command(1, {"type": "capture", "action": "start", "slot": 0}, 0.0)["type"] == "ok"
    assert m.tick(0.5) == []  # the capture session drives the slot now, not the tele-op gate
    port = runners[-1].port
    runners[-1].capture.on_reset_answer(True, "5", 0.5)
    m.tick(0.6)
    assert port.twists[-1] == (1.0, 0.0)  # ...and keeps going when the recording starts
    assert m.command(1, {"type": "key", "slot": 0, "key": "l"}, 0.7) is None
    assert m.tick(0.8) == [] and port.twists[-1] == (0.0, -1.0)
    assert m.command(2, {"type": "release"}, 0.9) is None  # another page closing changes nothing
    m.tick(1.0)
    assert port.twists[-1] == (0.0, -1.0)
    assert m.command(1, {"type": "release"}, 1.1) is None  # the capturing page closed: the robot stops
    m.tick(1.2)
    assert port.twists[-1] == (0.0, 0.0) and ctl.state == RUNNING
    # a capturing page that falls silent (a connection lost without a close) stops the robot too
    assert m.command(1, {"type": "key", "slot": 0, "key": "i"}, 1.3) is None
    m.tick(1.4)
    assert port.twists[-1] == (1.0, 0.0)
    m.command(1, {"type": "alive"}, 2.5)
    m.tick(3.9)
    assert port.twists[-1] == (1.0, 0.0)  # heard 1.4 s ago: still driving
    m.tick(4.1)
    assert port.twists[-1] == (0.0, 0.0) and ctl.state == RUNNING  # 1.6 s of silence: a stop
    # another page (or this one reconnected, with a new client id) that sends a key drives it now
    assert m.command(3, {"type": "key", "slot": 0, "key": "i"}, 4.2) is None
    m.tick(4.3)
    assert port.twists[-1] == (1.0, 0.0) and m.capture_client == 3


def test_a_capture_that_starts_holds_no_lock_while_its_runner_is_built(tmp_path):
    """Building the runner takes about a second (its own rclpy context): the pages, the tele-op and
    the node's ticks go on meanwhile; the key pressed during it is the command the capture holds."""
    import threading

    building, go = threading.Event(), threading.Event()
    runners: list[_Runner] = []

    def slow_factory(writer, slot, keys):
        building.set()
        assert go.wait(10)
        runners.append(_Runner(writer, slot, keys))
        return runners[-1]

    ctl = CaptureController(tmp_path / "demos", slow_factory, "toy", timeout=30.0)
    m = ViewModel(capture=ctl)
    m.teleop.drivable = {0}
    answers: list = []
    page = threading.Thread(
        target=lambda: answers.append(m.command(1, {"type": "capture", "action": "start", "slot": 0}, 0.0))
    )
    page.start()
    assert building.wait(10)
    # meanwhile (each of these would wait on the lock if the start held it)
    assert m.snapshot(0.1, -1)[0]["capture"]["state"] == "starting"
    assert m.command(1, {"type": "key", "slot": 0, "key": "i"}, 0.1) is None  # the tele-op still drives the slot
    assert m.tick(0.2) == [(0, 1.0, 0.0)]
    again = m.command(2, {"type": "capture", "action": "start", "slot": 0}, 0.2)
    assert again["type"] == "error" and "a capture is starting" in again["text"]
    go.set()
    page.join(10)
    assert answers == [{"type": "ok", "text": "capture start"}] and ctl.state == RUNNING
    assert m.tick(0.5) == []  # the capture drives the slot now...
    runners[-1].capture.on_reset_answer(True, "5", 0.5)
    m.tick(0.6)
    assert runners[-1].port.twists[-1] == (1.0, 0.0)  # ...with the command pressed while it started


def test_a_stop_or_a_closed_page_while_a_capture_starts_cancels_it(tmp_path):
    for cancel in ({"type": "capture", "action": "stop"}, {"type": "release"}):
        ctl, runners = _controller(tmp_path)
        m = ViewModel(capture=ctl)
        m.teleop.drivable = {0}
        assert m.begin_capture(1, {"type": "capture", "action": "start", "slot": 0}, 0.0) is None
        assert ctl.state == "starting"
        other = m.command(2, {"type": "release"}, 0.1)  # another page closing changes nothing
        assert other is None and ctl.state == "starting"
        m.command(1, cancel, 0.2)  # the page that started it: Stop, or gone
        ans = m.finish_capture(1, 0.3)
        assert ans["type"] == "error" and "stopped while it started" in ans["text"], ans
        assert runners[-1].closed and ctl.state == IDLE and m.capture_client is None
        assert m.command(1, {"type": "capture", "action": "start", "slot": 0}, 1.0)["type"] == "ok"  # again: fine


def test_a_capture_whose_runner_fails_or_outlives_the_view_goes_back_to_idle(tmp_path):
    def broken(writer, slot, keys):
        raise RuntimeError("no context")

    m = ViewModel(capture=CaptureController(tmp_path / "demos", broken, "toy", timeout=30.0))
    m.teleop.drivable = {0}
    ans = m.command(1, {"type": "capture", "action": "start", "slot": 0}, 0.0)
    assert ans["type"] == "error" and "no context" in ans["text"] and m.capture.state == IDLE
    assert m.command(1, {"type": "capture", "action": "start", "slot": "x"}, 0.0)["type"] == "error"
    ctl, runners = _controller(tmp_path)
    assert ctl.reserve(0) is None
    built = ctl.build()
    ctl.close()  # the view stops while the runner is built
    assert "the view is stopping" in ctl.install(built, 1.0, (0.0, 0.0)) and built.closed and ctl.state == IDLE


# -- the page's assets ------------------------------------------------------------------------------------
def test_page_assets_are_local():
    from ppod_ros.tools.view.web import STATIC_DIR

    html = (STATIC_DIR / "index.html").read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs and all(r.startswith("/static/") for r in refs), refs
    for r in refs:
        assert (STATIC_DIR / r.removeprefix("/static/")).is_file(), r
    js = (STATIC_DIR / "view.js").read_text()
    assert "http://" not in js and "https://" not in js


def test_host_warning():
    from ppod_ros.tools.view.app import host_warning

    assert host_warning("127.0.0.1") is None and host_warning("localhost") is None and host_warning("::1") is None
    w = host_warning("0.0.0.0")
    assert w is not None and "drive the robot" in w


@pytest.mark.parametrize("argv", [["--help"]])
def test_cli_help(argv, capsys):
    from ppod_ros.tools.cli import main

    with pytest.raises(SystemExit) as e:
        main(["view", *argv])
    assert e.value.code == 0 and "--foxglove" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, said",
    [(["--rate", "0"], "--rate must be > 0"), (["--set", "seed=3"], "--set changes the config: it needs --config")],
)
def test_cli_refuses_options_it_cannot_use(argv, said, capsys):
    from ppod_ros.tools.view.app import main

    assert main(argv) == 2 and said in capsys.readouterr().err
