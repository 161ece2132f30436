"""Episode bags (rosbag2 MCAP via rosbags), the wire layouts, EpisodeRecorder and episode_to_steps."""

from __future__ import annotations

import time

import numpy as np
import pytest

from ppod_ros.core import wire
from ppod_ros.core.episode import Episode, EpisodeRecorder, episode_to_steps
from ppod_ros.core.protocol import ActionMsg, StepMsg
from ppod_ros.io.bags import EpisodeFileError, read_episode, read_episode_info, write_episode

FIELDS = ("obs", "actions", "rewards", "terminated", "truncated", "logps", "values")


def make_episode(T=12, kind="image", act_dim=1, seed=0, hw=(8, 10), terminal="terminated") -> Episode:
    rng = np.random.default_rng(seed)
    if kind == "image":
        obs = rng.integers(0, 256, (T + 1, *hw, 3), dtype=np.uint8)
    else:
        obs = rng.normal(size=(T + 1, 5)).astype(np.float32)
    if act_dim == 1:
        actions = rng.integers(0, 9, (T, 1)).astype(np.float64)
    else:
        actions = rng.normal(size=(T, act_dim))
    rewards = rng.normal(size=T)
    term = np.zeros(T, bool)
    trunc = np.zeros(T, bool)
    if T:
        (term if terminal == "terminated" else trunc)[-1] = True
    values = rng.normal(size=T + 1)
    values[[min(1, T), T]] = np.nan
    return Episode(
        obs=obs,
        actions=actions,
        rewards=rewards,
        terminated=term,
        truncated=trunc,
        logps=rng.normal(size=T),
        values=values,
        meta={"task": "unit", "seed": 7, "success": True, "source": "demo", "note": [1, "x"], "nan": float("nan")},
    )


def assert_same(a: Episode, b: Episode, meta=True):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype, f
        assert x.shape == y.shape, f
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f
    if meta:
        ma, mb = dict(a.meta), dict(b.meta)
        na, nb = ma.pop("nan", None), mb.pop("nan", None)
        assert ma == mb
        assert (na is None and nb is None) or (np.isnan(na) and np.isnan(nb))


# --- wire layouts ------------------------------------------------------------------------------
def test_wire_step_action_state_roundtrip():
    s = StepMsg(
        episode=123,
        t=4,
        obs=None,
        reward=-0.5,
        terminated=False,
        truncated=True,
        action=np.array([2.0, -1.5]),
        logp=-0.25,
    )
    d = wire.encode_step(s)
    assert d.dtype == np.float64 and d.tolist() == [123, 4, -0.5, 0, 1, -0.25, 2.0, -1.5]
    assert [wire.STEP_INDEX[k] for k in wire.STEP_FIELDS] == list(range(wire.STEP_HEADER))
    back = wire.decode_step(d)
    assert back.key == (123, 4) and back.truncated and not back.terminated
    assert np.array_equal(back.action, s.action) and back.logp == -0.25
    assert wire.decode_step(wire.encode_step(StepMsg(1, 0, None))).action is None

    a = ActionMsg(episode=9, t=3, action=np.array([4.0]), logp=-1.0, value=0.75)
    da = wire.encode_action(a)
    assert da.tolist() == [9, 3, -1.0, 0.75, 4.0]
    b = wire.decode_action(da)
    assert (b.episode, b.t, b.logp, b.value) == (9, 3, -1.0, 0.75) and b.action.tolist() == [4.0]

    obs = np.array([1.5, -2.25, 3e-8], np.float32)
    u, t, o = wire.decode_state(wire.encode_state(5, 6, obs))
    assert (u, t) == (5, 6) and o.dtype == np.float32 and np.array_equal(o, obs)
    assert wire.key_from_stamp(*wire.stamp_from_key(2**31 - 1, 10**9 - 1)) == (2**31 - 1, 10**9 - 1)
    assert "| `step` |" in wire.markdown_table()


@pytest.mark.parametrize(
    "bad",
    [
        [1.0, 2.0],
        [0, 1, 0, 0, 0, 0],
        [1, -1, 0, 0, 0, 0],
        [1.5, 1, 0, 0, 0, 0],
        [1, 1, 0, 0.5, 0, 0],
        [np.nan, 1, 0, 0, 0, 0],
    ],
)
def test_wire_rejects_malformed(bad):
    with pytest.raises(wire.WireError):
        wire.decode_step(np.asarray(bad, dtype=np.float64))


def test_image_from_bytes_handles_row_padding():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :9] = img.reshape(2, 9)
    assert np.array_equal(wire.image_from_bytes(padded.tobytes(), 2, 3, "rgb8", 12), img)
    with pytest.raises(wire.WireError):
        wire.image_from_bytes(img.tobytes(), 2, 3, "bgr8")


def test_fast_float_array_decoder_matches_rosbags():
    from ppod_ros.io.bags import _f64_data, _typestore

    ts = _typestore()
    F = ts.types["std_msgs/msg/Float64MultiArray"]
    L = ts.types["std_msgs/msg/MultiArrayLayout"]
    D = ts.types["std_msgs/msg/MultiArrayDimension"]
    for data in (np.zeros(0), np.array([1.0]), np.array([np.nan, -0.0, 1e300, 7.0])):
        for layout in (
            L(dim=[], data_offset=0),
            L(dim=[D(label="x", size=data.size, stride=data.size)], data_offset=0),
        ):
            raw = bytes(ts.serialize_cdr(F(layout=layout, data=data), "std_msgs/msg/Float64MultiArray"))
            assert np.array_equal(_f64_data(raw, ts.deserialize_cdr), data, equal_nan=True)


# --- write / read ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["image", "vector"])
@pytest.mark.parametrize("form", ["x.mcap", "bagdir"])
def test_roundtrip_exact(tmp_path, kind, form):
    ep = make_episode(kind=kind, act_dim=1 if kind == "image" else 3)
    p = write_episode(tmp_path / form, ep)
    back = read_episode(p)
    assert_same(ep, back)
    # the bag is a rosbag2 bag whose topics are exactly the step topics
    from rosbags.rosbag2 import Reader

    with Reader(p) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        counts = {c.topic: c.msgcount for c in r.connections}
        stamps = [ts for _, ts, _ in r.messages()]
    obs_topic = wire.TOPIC_IMAGE if kind == "image" else wire.TOPIC_STATE
    assert topics == {
        obs_topic: wire.TOPIC_TYPES[obs_topic],
        "step": wire.MSGTYPE_FLOAT_ARRAY,
        "action": wire.MSGTYPE_FLOAT_ARRAY,
    }
    assert set(counts.values()) == {len(ep) + 1}
    assert all(b > a for a, b in zip(stamps, stamps[1:]))  # strictly monotonic
    info = read_episode_info(p)
    assert info["ppod.task"] == "unit" and info["ppod.length"] == str(len(ep))
    assert info["ppod.success"] == "true" and info["ppod.source"] == "demo" and info["ppod.seed"] == "7"
    assert float(info["ppod.return"]) == pytest.approx(ep.ret)


def test_image_messages_carry_the_step_key(tmp_path):
    from rosbags.rosbag2 import Reader

    from ppod_ros.io.bags import _typestore

    ep = make_episode(T=4)
    p = write_episode(tmp_path / "e.mcap", ep, uid=4242)
    ts = _typestore()
    with Reader(p) as r:
        conn = [c for c in r.connections if c.topic == wire.TOPIC_IMAGE]
        msgs = [ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in r.messages(connections=conn)]
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in msgs] == [(4242, t) for t in range(5)]
    assert {m.header.frame_id for m in msgs} == {"camera"} and {m.encoding for m in msgs} == {"rgb8"}
    assert {(m.height, m.width, m.step) for m in msgs} == {(8, 10, 30)}


def test_float64_vector_obs_and_truncation_roundtrip(tmp_path):
    ep = make_episode(kind="vector", terminal="truncated")
    ep.obs = ep.obs.astype(np.float64) * 1e-3
    assert_same(ep, read_episode(write_episode(tmp_path / "v.mcap", ep)))


def test_uncompressed_and_zero_length(tmp_path):
    ep = make_episode(T=0, kind="vector")
    ep.meta = {"task": "unit"}
    assert_same(ep, read_episode(write_episode(tmp_path / "z.mcap", ep, compress=False)))


def test_write_refuses_to_overwrite_unless_asked(tmp_path):
    ep = make_episode(T=3)
    p = write_episode(tmp_path / "e.mcap", ep)
    with pytest.raises(FileExistsError):
        write_episode(p, ep)
    ep2 = make_episode(T=3, seed=1)
    write_episode(p, ep2, overwrite=True)
    assert_same(ep2, read_episode(p))
    d = write_episode(tmp_path / "d", ep)
    write_episode(d, ep2, overwrite=True)
    assert_same(ep2, read_episode(d))
    assert [x.name for x in tmp_path.iterdir() if x.name.startswith(".")] == []  # no temp leftovers


def test_expect_task(tmp_path):
    p = write_episode(tmp_path / "e.mcap", make_episode(T=3))
    assert read_episode(p, expect_task="unit").meta["task"] == "unit"
    with pytest.raises(EpisodeFileError, match="task 'unit', expected 'other'") as ei:
        read_episode(p, expect_task="other")
    assert str(p) in str(ei.value)


def test_missing_file_and_non_bags(tmp_path):
    with pytest.raises(EpisodeFileError, match="no such file") as ei:
        read_episode(tmp_path / "nope.mcap")
    assert "nope.mcap" in str(ei.value) and isinstance(ei.value, ValueError)
    txt = tmp_path / "notes.mcap"
    txt.write_text("hello, I am not a bag\n")
    with pytest.raises(EpisodeFileError, match="not a rosbag2 bag") as ei:
        read_episode(txt)
    assert str(txt) in str(ei.value)
    empty = tmp_path / "emptydir"
    empty.mkdir()
    with pytest.raises(EpisodeFileError, match="not a rosbag2 bag") as ei:
        read_episode(empty)
    assert str(empty) in str(ei.value)
    zero = tmp_path / "zero.mcap"
    zero.write_bytes(b"")
    with pytest.raises(EpisodeFileError, match=str(zero)):
        read_episode(zero)


@pytest.mark.parametrize("form", ["x.mcap", "bagdir"])
def test_truncated_bag_rejected(tmp_path, form):
    p = write_episode(tmp_path / form, make_episode(T=30))
    f = p if p.is_file() else next(p.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeFileError, match="truncated") as ei:
        read_episode(p)
    assert str(p) in str(ei.value)


@pytest.mark.parametrize("compress", [True, False])
def test_corrupted_bag_rejected(tmp_path, compress):
    p = write_episode(tmp_path / "c.mcap", make_episode(T=30), compress=compress)
    data = bytearray(p.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 16] = b"\x5a" * 16
    p.write_bytes(bytes(data))
    with pytest.raises(EpisodeFileError, match="corrupt") as ei:
        read_episode(p)
    assert str(p) in str(ei.value)


def test_corruption_anywhere_raises_episode_file_error_only(tmp_path):
    good = write_episode(tmp_path / "g.mcap", make_episode(T=10, kind="vector"))
    data = good.read_bytes()
    rng = np.random.default_rng(0)
    positions = list(rng.integers(0, len(data) - 8, 40)) + [0, 9, len(data) - 30, len(data) - 8]
    for i, pos in enumerate(positions):
        bad = bytearray(data)
        bad[pos : pos + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        p = tmp_path / f"bad{i}.mcap"
        p.write_bytes(bytes(bad))
        try:
            read_episode(p)
        except EpisodeFileError as exc:
            assert str(p) in str(exc)
        # else: bytes that nothing depends on (e.g. the writer's library string) were hit


def _raw_bag(path, topics, n_obs, n_steps, uid_of=lambda t: 5, msgtype_obs=None):
    """A hand-made bag (via rosbags) to test validation of foreign recordings."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ppod_ros.io.bags import _typestore

    ts = _typestore()
    F = ts.types["std_msgs/msg/Float64MultiArray"]
    L = ts.types["std_msgs/msg/MultiArrayLayout"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            t: w.add_connection(
                t, msgtype_obs if (t == "state" and msgtype_obs) else wire.MSGTYPE_FLOAT_ARRAY, typestore=ts
            )
            for t in topics
        }
        stamp = 0
        for t in range(max(n_obs, n_steps)):
            if "state" in conns and t < n_obs:
                if msgtype_obs:
                    msg = ts.types[msgtype_obs](data="x")
                    w.write(conns["state"], stamp, ts.serialize_cdr(msg, msgtype_obs))
                else:
                    w.write(
                        conns["state"],
                        stamp,
                        ts.serialize_cdr(
                            F(layout=L(dim=[], data_offset=0), data=wire.encode_state(uid_of(t), t, np.zeros(2))),
                            wire.MSGTYPE_FLOAT_ARRAY,
                        ),
                    )
            if "step" in conns and t < n_steps:
                d = wire.encode_step_fields(uid_of(t), t, 0.0, False, t == n_steps - 1, 0.0, None if t == 0 else [1.0])
                w.write(
                    conns["step"],
                    stamp + 1,
                    ts.serialize_cdr(F(layout=L(dim=[], data_offset=0), data=d), wire.MSGTYPE_FLOAT_ARRAY),
                )
            stamp += 10
    return path


def test_missing_topics(tmp_path):
    p = _raw_bag(tmp_path / "only_step", ["step"], 0, 4)
    with pytest.raises(EpisodeFileError, match="missing topics: camera/image_raw or state") as ei:
        read_episode(p)
    assert str(p) in str(ei.value)
    p = _raw_bag(tmp_path / "only_obs", ["state"], 4, 0)
    with pytest.raises(EpisodeFileError, match="missing topics: step"):
        read_episode(p)


def test_foreign_recording_without_action_topic_reads_with_nan_values(tmp_path):
    ep = read_episode(_raw_bag(tmp_path / "ok", ["state", "step"], 4, 4))
    assert len(ep) == 3 and np.isnan(ep.values).all() and ep.truncated[-1]
    assert ep.obs.dtype == np.float32 and ep.meta["length"] == 3


def test_inconsistent_lengths_and_keys(tmp_path):
    with pytest.raises(EpisodeFileError, match="inconsistent lengths"):
        read_episode(_raw_bag(tmp_path / "a", ["state", "step"], 3, 5))
    with pytest.raises(EpisodeFileError, match="inconsistent lengths"):
        read_episode(_raw_bag(tmp_path / "b", ["state", "step"], 6, 5))
    with pytest.raises(EpisodeFileError, match="several episodes"):
        read_episode(_raw_bag(tmp_path / "c", ["state", "step"], 4, 4, uid_of=lambda t: 5 if t < 2 else 6))
    with pytest.raises(EpisodeFileError, match="has type"):
        read_episode(_raw_bag(tmp_path / "d", ["state", "step"], 4, 4, msgtype_obs="std_msgs/msg/String"))


def test_metadata_length_mismatch(tmp_path):
    d = write_episode(tmp_path / "bag", make_episode(T=5, kind="vector"))
    meta_file = d / "metadata.yaml"
    text = meta_file.read_text()
    assert text.count("ppod.length: '5'") == 1
    # only that value changes: a YAML round trip (PyYAML's 1.1 dump, read back as YAML 1.2) could
    # also retype the random checksum, e.g. '1234e567', and fail on that instead
    meta_file.write_text(text.replace("ppod.length: '5'", "ppod.length: '7'"))
    with pytest.raises(EpisodeFileError, match="metadata says 7 steps"):
        read_episode(d)


def test_read_speed_1000_steps_84x84(tmp_path):
    ep = make_episode(T=1000, hw=(84, 84))
    t0 = time.perf_counter()
    p = write_episode(tmp_path / "big.mcap", ep)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    back = read_episode(p)
    t_read = time.perf_counter() - t0
    assert_same(ep, back)
    print(f"1000-step 84x84 episode: write {t_write:.3f} s, read {t_read:.3f} s")
    assert t_read < 1.0


# --- recorder ------------------------------------------------------------------------------------
def stream(ep: Episode, uid: int, values=True):
    """The live message stream of ``ep``: StepMsg t, then the learner's ActionMsg t."""
    msgs = []
    for t in range(len(ep) + 1):
        if t == 0:
            msgs.append(StepMsg(uid, 0, ep.obs[0]))
        else:
            msgs.append(
                StepMsg(
                    uid,
                    t,
                    ep.obs[t],
                    float(ep.rewards[t - 1]),
                    bool(ep.terminated[t - 1]),
                    bool(ep.truncated[t - 1]),
                    ep.actions[t - 1].copy(),
                    float(ep.logps[t - 1]),
                )
            )
        if values:
            a = ep.actions[t] if t < len(ep) else np.zeros(ep.actions.shape[1])
            lp = float(ep.logps[t]) if t < len(ep) else 0.0
            msgs.append(ActionMsg(uid, t, a.copy(), lp, float(ep.values[t])))
    return msgs


def feed(rec: EpisodeRecorder, msgs):
    out = []
    for m in msgs:
        r = rec.on_step(m) if isinstance(m, StepMsg) else rec.on_action(m)
        if r is not None:
            out.append(r)
    return out


def test_recorder_builds_the_episode():
    ep = make_episode(T=6, kind="vector", act_dim=2)
    rec = EpisodeRecorder({"task": "unit"}, success_threshold=0.0)
    got = feed(rec, stream(ep, 77))
    assert len(got) == 1
    assert_same(ep, got[0], meta=False)
    assert got[0].meta["episode_uid"] == 77 and got[0].meta["length"] == 6 and got[0].meta["task"] == "unit"
    assert got[0].meta["success"] == (ep.ret > 0.0) and got[0].meta["return"] == pytest.approx(ep.ret)
    assert not rec.active and rec.n_finished == 1


def test_recorder_returns_on_the_answer_to_the_last_step():
    ep = make_episode(T=3, kind="vector")
    msgs = stream(ep, 5)
    rec = EpisodeRecorder()
    assert feed(rec, msgs[:-1]) == []  # terminal step seen, its value not yet
    out = rec.on_action(msgs[-1])
    assert out is not None and out.values[-1] == msgs[-1].value or np.isnan(msgs[-1].value)


def test_recorder_without_values():
    ep = make_episode(T=4, kind="vector")
    steps = [m for m in stream(ep, 9) if isinstance(m, StepMsg)]
    rec = EpisodeRecorder(wait_for_value=False)
    got = feed(rec, steps)
    assert len(got) == 1 and np.isnan(got[0].values).all()
    # waiting for a value that never comes: the next episode's start hands it over
    rec = EpisodeRecorder()
    assert feed(rec, steps) == []
    assert rec.finish() is not None
    rec = EpisodeRecorder()
    feed(rec, steps)
    nxt = rec.on_step(StepMsg(10, 0, ep.obs[0]))
    assert nxt is not None and len(nxt) == 4 and np.isnan(nxt.values[-1]) and rec.uid == 10


def test_recorder_drops_partials_and_reports():
    ep = make_episode(T=6, kind="vector")
    msgs = stream(ep, 3)
    problems = []
    rec = EpisodeRecorder(on_problem=problems.append)
    # a jump in t aborts the partial episode
    jump = [m for m in msgs if not (isinstance(m, StepMsg) and m.t == 3)]
    assert feed(rec, jump) == []
    assert rec.n_aborted == 1 and problems and "does not continue" in problems[0]
    # wrong uid mid-episode aborts too
    rec = EpisodeRecorder(on_problem=problems.append)
    feed(rec, msgs[:5])
    other = stream(ep, 4)
    assert rec.on_step(other[2]) is None and rec.n_aborted == 1 and not rec.active
    # a fresh t == 0 then records normally
    assert len(feed(rec, other)) == 1
    # explicit abort
    rec = EpisodeRecorder()
    feed(rec, msgs[:6])
    rec.abort()
    assert not rec.active and feed(rec, msgs[6:]) == []  # the rest of a dropped episode is ignored
    # stale actions are ignored
    rec = EpisodeRecorder()
    rec.on_step(StepMsg(1, 0, ep.obs[0]))
    assert rec.on_action(ActionMsg(2, 0)) is None and rec.on_action(ActionMsg(1, 5)) is None
    assert rec.n_stale_actions == 2


# --- replay -------------------------------------------------------------------------------------
def test_episode_to_steps_is_a_replay():
    ep = make_episode(T=5, kind="vector", act_dim=2)
    ep.logps[:] = -3.0  # behaviour log-probs are replaced by 0
    steps = episode_to_steps(ep, 99)
    assert [s.key for s in steps] == [(99, t) for t in range(6)]
    assert steps[0].action is None and steps[0].reward == 0.0 and steps[0].logp == 0.0
    for t, s in enumerate(steps[1:], start=1):
        assert s.logp == 0.0
        assert np.array_equal(s.action, ep.actions[t - 1]) and s.action.dtype == np.float64
        assert s.reward == ep.rewards[t - 1] and s.terminated == ep.terminated[t - 1]
        assert s.truncated == ep.truncated[t - 1] and np.array_equal(s.obs, ep.obs[t])
    assert steps[-1].done and not any(s.done for s in steps[:-1])


def test_record_write_read_replay_loop(tmp_path):
    ep = make_episode(T=7, kind="image")
    got = feed(EpisodeRecorder({"task": "unit"}), stream(ep, 11))[0]
    back = read_episode(write_episode(tmp_path / "loop.mcap", got))
    assert_same(got, back)
    assert back.meta["episode_uid"] == 11
    assert read_episode_info(tmp_path / "loop.mcap")["ppod.episode_uid"] == "11"
    replay = episode_to_steps(back, 12)
    again = feed(EpisodeRecorder(wait_for_value=False), replay)[0]
    assert np.array_equal(again.actions, ep.actions) and np.array_equal(again.obs, ep.obs)
    assert np.all(again.logps == 0.0)
