"""Message conversion, topic table, ROS environment and tool helpers: no DDS traffic."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ppod_ros.core.protocol import ActionMsg, StepMsg  # noqa: E402
from ppod_ros.core.sessions.pairing import StepPairer  # noqa: E402
from ppod_ros.ros import codecs as rc  # noqa: E402

pytestmark = pytest.mark.ros

DISCRETE = rc.ActionSpec(True, 1, 4)


def test_image_round_trip_and_layout():
    codec = rc.ObsCodec((6, 5, 3), np.uint8)
    obs = np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    msg = codec.encode(123, 7, obs)
    assert type(msg).__name__ == "Image" and codec.topic == "camera/image_raw"
    assert (msg.encoding, msg.height, msg.width, msg.step) == ("rgb8", 6, 5, 15)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (123, 7, "camera")
    uid, t, back = codec.decode(msg)
    assert (uid, t) == (123, 7) and back.dtype == np.uint8 and np.array_equal(back, obs)
    assert rc.peek_key(msg) == (123, 7)


def test_image_with_row_padding_decodes():
    obs = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = rc.encode_image(5, 0, obs)
    msg.step = 12
    msg.data = bytes(np.pad(obs.reshape(2, 9), ((0, 0), (0, 3))).tobytes())
    assert np.array_equal(rc.decode_image(msg, (2, 3, 3))[2], obs)


@pytest.mark.parametrize(
    "mutate,kind",
    [
        (lambda m: setattr(m, "encoding", "bgr8"), "encoding"),
        (lambda m: setattr(m, "height", 5), "size"),
        (lambda m: setattr(m, "data", bytes(10)), "size"),
        (lambda m: setattr(m.header.stamp, "sec", 0), "key"),
    ],
)
def test_image_validation(mutate, kind):
    codec = rc.ObsCodec((6, 5, 3), np.uint8)
    msg = codec.encode(9, 1, np.zeros((6, 5, 3), np.uint8))
    mutate(msg)
    with pytest.raises(rc.MessageError) as e:
        codec.decode(msg)
    assert e.value.kind == kind and str(e.value)


def test_state_round_trip_and_validation():
    codec = rc.ObsCodec((4,), np.float32)
    obs = np.array([0.5, -1, 2, 3], np.float32)
    msg = codec.encode(11, 3, obs)
    assert type(msg).__name__ == "Float64MultiArray" and codec.topic == "state"
    assert list(msg.data) == [11, 3, 0.5, -1, 2, 3]
    uid, t, back = codec.decode(msg)
    assert (uid, t) == (11, 3) and back.dtype == np.float32 and np.array_equal(back, obs)
    bad = codec.encode(11, 3, obs)
    bad.data[3] = float("nan")
    with pytest.raises(rc.MessageError, match="not finite") as e:
        codec.decode(bad)
    assert e.value.kind == "nan"
    with pytest.raises(rc.MessageError) as e:
        rc.ObsCodec((5,), np.float32).decode(msg)
    assert e.value.kind == "size"
    with pytest.raises(rc.MessageError):
        codec.encode(11, 3, np.zeros(3))


def test_step_round_trip():
    first = StepMsg(42, 0, None)
    m = rc.encode_step(first)
    assert list(m.data) == [42, 0, 0, 0, 0, 0]
    back = rc.decode_step(m, DISCRETE)
    assert back.key == (42, 0) and back.action is None and back.obs is None
    s = StepMsg(42, 5, None, reward=1.5, terminated=False, truncated=True, action=np.array([3.0]), logp=-0.25)
    m = rc.encode_step(s)
    assert list(m.data) == [42, 5, 1.5, 0, 1, -0.25, 3]
    back = rc.decode_step(m, DISCRETE)
    assert (back.key, back.reward, back.terminated, back.truncated, back.logp) == ((42, 5), 1.5, False, True, -0.25)
    assert back.action.tolist() == [3.0]


@pytest.mark.parametrize(
    "data,kind",
    [
        ([42, 1, 0, 0, 0], "size"),  # header too short
        ([42, 1, float("nan"), 0, 0, 0, 1], "nan"),
        ([42, 1, 0, 0.5, 0, 0, 1], "range"),  # flag not 0/1
        ([42, 1, 0, 0, 0, 0, 7], "range"),  # action outside Discrete(4)
        ([42, 1, 0, 0, 0, 0, 1, 2], "size"),  # action of the wrong size
        ([42, 1, 0, 0, 0, 0], "size"),  # t > 0 without the executed action
        ([42, 0, 0, 0, 0, 0, 1], "size"),  # t = 0 with an action
        ([42, 0, 0, 1, 0, 0], "range"),  # an episode cannot end at t = 0
        ([-3, 1, 0, 0, 0, 0, 1], "key"),
        ([42, 1.5, 0, 0, 0, 0, 1], "key"),
    ],
)
def test_step_validation(data, kind):
    from std_msgs.msg import Float64MultiArray

    m = Float64MultiArray()
    m.data = [float(x) for x in data]
    with pytest.raises(rc.MessageError) as e:
        rc.decode_step(m, DISCRETE)
    assert e.value.kind == kind, str(e.value)


@pytest.mark.parametrize("uid", [float("nan"), float("inf"), -float("inf")])
def test_a_step_decoder_with_a_skip_rejects_a_non_finite_uid_instead_of_raising(uid):
    """The replay node's decoder skips its own replays by uid before decoding: a NaN or infinite uid
    must reach the validation (a rejection) rather than raise in the subscription callback."""
    from std_msgs.msg import Float64MultiArray

    rejected, asked = [], []
    dec = rc.StepDecoder(
        rc.ObsCodec((4,), np.float32),
        DISCRETE,
        reject=lambda kind, detail: rejected.append(kind),
        skip=lambda slot, u: asked.append(u) or False,
    )
    m = Float64MultiArray()
    m.data = [uid, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert dec.record(0, m) is None and dec.record(0, rc.encode_f64_cdr(m.data)) is None
    state = Float64MultiArray()
    state.data = [uid, 1.0, 0.1, 0.2, 0.3, 0.4]
    assert dec.obs(0, state) is None
    assert len(rejected) == 3 and asked == []
    m.data = [42.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    dec.record(0, m)
    assert asked == [42]  # a finite uid is still asked about


def test_action_round_trip_and_validation():
    a = ActionMsg(7, 2, np.array([3.0]), -0.5, 0.25)
    m = rc.encode_action(a)
    assert list(m.data) == [7, 2, -0.5, 0.25, 3]
    back = rc.decode_action(m, DISCRETE)
    assert (back.key, back.logp, back.value, back.action.tolist()) == ((7, 2), -0.5, 0.25, [3.0])
    # the value may be unknown (NaN); the action may not
    assert np.isnan(
        rc.decode_action(rc.encode_action(ActionMsg(7, 2, np.array([1.0]), 0.0, float("nan"))), DISCRETE).value
    )
    for bad, kind in (
        (np.array([4.0]), "range"),
        (np.array([1.5]), "range"),
        (np.array([np.nan]), "nan"),
        (np.array([1.0, 2.0]), "size"),
    ):
        with pytest.raises(rc.MessageError) as e:
            rc.decode_action(rc.encode_action(ActionMsg(7, 2, bad, 0.0, 0.0)), DISCRETE)
        assert e.value.kind == kind
    box = rc.ActionSpec(False, 2)
    assert rc.decode_action(rc.encode_action(ActionMsg(7, 2, np.array([5.0, -9.0]))), box).action.tolist() == [
        5.0,
        -9.0,
    ]


def test_action_spec_from_gym_spaces():
    import gymnasium as gym

    assert rc.ActionSpec.from_space(gym.spaces.Discrete(9)) == rc.ActionSpec(True, 1, 9, 0)
    assert rc.ActionSpec.from_space(gym.spaces.Box(-1, 1, (2, 3))) == rc.ActionSpec(False, 6)


def test_pairer_joins_by_key_in_any_order():
    p = StepPairer(max_pending=2)

    def rec(uid, t):
        return rc.decode_step(rc.encode_step(StepMsg(uid, t, None, action=None if t == 0 else np.array([1.0]))))

    assert p.add_record(0, rec(5, 0)) is None
    assert p.add_obs(1, 5, 0, "other slot") is None
    s = p.add_obs(0, 5, 0, "obs0")
    assert s.key == (5, 0) and s.obs == "obs0"
    assert p.add_obs(0, 5, 2, "obs2") is None  # arrives before its record
    assert p.add_obs(0, 5, 1, "obs1") is None
    assert p.add_record(0, rec(5, 1)).obs == "obs1"
    assert p.add_record(0, rec(5, 2)).obs == "obs2"
    for t in range(3, 7):  # unmatched halves are bounded
        p.add_obs(0, 5, t, t)
    assert p.pending(0) == 2 and p.dropped == 2


def test_encoding_speed():
    import time

    codec = rc.ObsCodec((84, 84, 3), np.uint8)
    obs = np.zeros((84, 84, 3), np.uint8)
    t0 = time.perf_counter()
    for _ in range(200):
        codec.decode(codec.encode(1, 1, obs))
    assert (time.perf_counter() - t0) / 200 < 2e-3  # ~30 us here; a Python loop over bytes is ~5 ms


# --- topic table ----------------------------------------------------------------------------------
def test_topic_table_and_markdown():
    from ppod_ros.core import wire
    from ppod_ros.ros import topics

    for name, type_name in wire.TOPIC_TYPES.items():  # the table agrees with the wire layouts
        spec = next(t for t in topics.TOPICS.values() if t.name == name)
        assert spec.type == type_name and spec.qos == "training" and spec.per_slot
    assert topics.TOPICS["diagnostics"].name == "/diagnostics"
    assert topics.TOPICS["preview"].qos == "preview"
    assert topics.slot_topic("env", 3, "step") == "env3/step"
    assert topics.slot_topic("env", 3, "reset") == "env3/reset"
    assert topics.slot_topic("env", 3, "diagnostics") == "/diagnostics"
    md = topics.markdown()
    for t in topics.TOPICS.values():
        assert t.type in md
    assert "std_srvs/srv/Trigger" in md
    from rclpy.qos import ReliabilityPolicy

    assert topics.qos("training").reliability == ReliabilityPolicy.RELIABLE
    assert topics.qos("preview").reliability == ReliabilityPolicy.BEST_EFFORT
    from sensor_msgs.msg import Image
    from std_srvs.srv import Trigger

    assert topics.msg_class("sensor_msgs/msg/Image") is Image
    assert topics.msg_class("std_srvs/srv/Trigger") is Trigger
    for bad in ("nope", "std_msgs/msg/NoSuchType", "no_such_pkg/msg/X"):
        with pytest.raises(ValueError):
            topics.msg_class(bad)


# --- environment -------------------------------------------------------------------------------
def test_ros_environment_defaults():
    from ppod_ros.ros import environment as rosenv

    env = rosenv.ros_environment({"PATH": "/bin", "LD_LIBRARY_PATH": "/x"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["LD_LIBRARY_PATH"] == "/x"
    assert rosenv.ros_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": ""})["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    user = rosenv.ros_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}, domain_id=150)
    assert user["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "OFF" and user["ROS_DOMAIN_ID"] == "150"
    assert rosenv.effective_domain_id({}) == rosenv.DEFAULT_DOMAIN_ID
    assert rosenv.effective_domain_id({"ROS_DOMAIN_ID": "17"}) == 17
    with pytest.raises(ValueError):
        rosenv.ros_environment({}, domain_id=300)
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE" not in {"PATH": "/bin"}  # the base is not modified


def test_every_process_that_joins_dds_applies_the_localhost_default_first():
    """Rule: every process the project starts stays on this host unless the user says otherwise.
    A file that calls ``rclpy.init`` (a node, a tool, a benchmark or one of its children) calls
    ``apply_ros_defaults`` as well (bench/view_overhead.py's own probe did not)."""
    import re
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    files = [
        p for d in ("ppod_ros", "bench", "sim_node", "replay_node", "learner_node") for p in (repo / d).rglob("*.py")
    ]
    inits = [p for p in files if re.search(r"rclpy\.init\(", p.read_text())]
    assert len(inits) >= 5  # the node runtime, the topic tools, four benchmarks at least
    missing = [str(p.relative_to(repo)) for p in inits if "apply_ros_defaults(" not in p.read_text()]
    assert not missing, f"rclpy.init without apply_ros_defaults in {missing}"


def test_cleanup_shm_removes_only_new_unused_files(tmp_path):
    from ppod_ros.ros import environment as rosenv

    if not rosenv.SHM_DIR.is_dir():
        pytest.skip("no /dev/shm")
    before = rosenv.shm_files()
    stale = rosenv.SHM_DIR / f"fastrtps_ppodtest_{os.getpid()}_stale"
    held = rosenv.SHM_DIR / f"fastrtps_ppodtest_{os.getpid()}_held"
    stale.write_bytes(b"x")
    held.write_bytes(b"x")
    with open(held, "rb"):
        removed = rosenv.cleanup_shm(before)
        assert stale.name in removed and not stale.exists()
        assert held.exists()
    held.unlink()
    assert not (set(removed) & before)


def test_declare_coercion():
    # the one coercer behind files, --set and ROS parameters (ppod_ros.ros.params reads through it)
    from ppod_ros.core.config import coerce

    assert coerce(float, 1, "x") == 1.0 and isinstance(coerce(float, 1, "x"), float)
    assert coerce(int, 4.0, "x") == 4 and isinstance(coerce(int, 4.0, "x"), int)
    assert coerce(bool, "false", "x") is False
    with pytest.raises(ValueError):
        coerce(int, 4.5, "x")
    with pytest.raises(ValueError):
        coerce(bool, 3, "x")


# --- launcher / tools helpers --------------------------------------------------------------------
def test_params_document_and_node_specs(tmp_path):
    import dataclasses

    import yaml

    from ppod_ros.core.config import Config, load_config, params_document, write_params_file
    from ppod_ros.tools import launch

    cfg = Config()
    cfg = dataclasses.replace(cfg, env_kwargs={}, num_envs=5, ros=dataclasses.replace(cfg.ros, sim_processes=2))
    doc = params_document(cfg)
    params = doc["/**"]["ros__parameters"]
    assert "env_kwargs" not in params and params["ppo"]["clip"] == cfg.ppo.clip
    assert yaml.safe_load(yaml.safe_dump(doc)) == doc
    back = load_config(write_params_file(cfg, tmp_path / "p.yaml", "a header\nof two lines"))
    assert back == dataclasses.replace(cfg, task=cfg.env_id)  # round trip (an empty task means env_id)
    specs = launch.node_specs(cfg)
    assert [s.name for s in specs] == ["replay_node", "sim_node_0", "sim_node_1", "learner_node"]
    assert specs[1].extra == ["-p", "ros.first_slot:=0", "-p", "ros.num_slots:=3"]
    assert specs[2].extra == ["-p", "ros.first_slot:=3", "-p", "ros.num_slots:=2"]


def test_message_to_yaml_and_hz_stats():
    from std_msgs.msg import Float64MultiArray

    from ppod_ros.tools.topic_tools import get_field, hz_stats, message_to_yaml

    m = Float64MultiArray()
    m.data = [float(i) for i in range(5)]
    text = message_to_yaml(m, truncate_length=3)
    assert "layout:" in text and "- 0.0" in text and "- '...'" in text and "- 3.0" not in text
    assert get_field(m, "data.1") == 1.0
    rate, mn, mx, sd = hz_stats([0.0, 0.1, 0.2, 0.3])
    assert rate == pytest.approx(10.0) and mn == pytest.approx(0.1) and sd == pytest.approx(0.0, abs=1e-9)
    assert hz_stats([1.0]) is None


def test_topic_hz_says_no_new_messages_once_the_publisher_stops():
    from ppod_ros.tools.topic_tools import hz_line

    window = [0.0, 0.1, 0.2, 0.3]
    assert hz_line([], 0) == "waiting for messages"
    assert hz_line([0.0], 1) == "waiting for messages"  # one message: no interval yet
    assert hz_line(window, 4).startswith("average rate: 10.000") and "window: 4" in hz_line(window, 4)
    assert hz_line(window, 0) == "no new messages"  # the same window a second later: not its rate again


def test_parameters_markdown_has_one_row_per_parameter():
    import dataclasses

    from ppod_ros.core.config import RosConfig, parameters
    from ppod_ros.ros.params import parameters_markdown

    rows = [line for line in parameters_markdown().splitlines() if line.startswith("| `")]
    names = [row.split("`")[1] for row in rows]
    assert names == [p.name for p in parameters()]  # one row per leaf, in declaration order
    assert {f"ros.{f.name}" for f in dataclasses.fields(RosConfig)} <= set(names)  # every ros.* field
    for p, row in zip(parameters(), rows):
        escaped = p.doc.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")  # Markdown-safe
        assert p.doc and escaped in row  # with its one-line description


def test_docs_tables_are_current():
    """docs/ros.md embeds the generated topic table (``python -m ppod_ros.ros.topics --markdown``)
    and the ros.* parameter table (``--parameters``); regenerate them when this fails."""
    from pathlib import Path

    from ppod_ros.ros import topics
    from ppod_ros.ros.params import parameters_markdown

    root = Path(__file__).resolve().parents[1]
    for name in ("docs/ros.md", "README.md"):  # `python -m ppod_ros.ros.topics --write-docs README.md docs/ros.md`
        doc = (root / name).read_text()
        assert topics.markdown() in doc, name
        assert parameters_markdown() in doc, name


def test_an_answer_without_action_values_is_enough_for_a_final_step():
    from gymnasium.spaces import Discrete
    from std_msgs.msg import Float64MultiArray

    spec = rc.ActionSpec.from_space(Discrete(3))
    msg = Float64MultiArray()
    msg.data = [7.0, 4.0, -0.1, float("nan")]  # uid, t, logp, value; no action
    a = rc.decode_action(msg, spec)
    assert a.key == (7, 4) and a.action.size == 0 and np.isnan(a.value)
    msg.data = [7.0, 4.0, -0.1, 0.5, 5.0]  # an action, but outside the space: still refused
    with pytest.raises(rc.MessageError) as e:
        rc.decode_action(msg, spec)
    assert e.value.kind == "range"


def test_reset_clients_tell_a_failed_call_from_an_answer_that_failed_to_be_handled():
    """A failed call is answered as a refusal; an error while handling a real answer is not
    turned into a second, made-up refusal of the same request."""
    import warnings

    from rclpy.task import Future

    from ppod_ros.ros.runtime import ResetClients

    class Client:
        def __init__(self):
            self.futures = []

        def service_is_ready(self):
            return True

        def call_async(self, request):
            self.futures.append(Future())
            return self.futures[-1]

    class Node:
        def create_client(self, srv, name):
            return Client()

    calls = []

    def on_answer(slot, ok, message):
        calls.append((slot, ok, message))
        if ok:
            raise RuntimeError("a bug in the session")

    clients = ResetClients(Node(), "env", [0], on_answer)
    assert clients.request(0)
    fut = clients.clients[0].futures[-1]
    answer = type("Answer", (), {"success": True, "message": "7"})()
    with warnings.catch_warnings(record=True):  # rclpy reports a done callback's exception as a warning
        warnings.simplefilter("always")
        fut.set_result(answer)
    assert calls == [(0, True, "7")]
    assert clients.request(0)
    clients.clients[0].futures[-1].set_exception(OSError("the service went away"))
    assert calls[-1][:2] == (0, False) and "the service went away" in calls[-1][2]


def test_a_heartbeat_says_its_word_from_its_thread_until_stopped():
    import time

    from ppod_ros.ros.runtime import Heartbeat

    said: list[float] = []
    beat = Heartbeat(0.05, lambda: said.append(time.monotonic()))
    beat.start()
    time.sleep(0.4)
    beat.stop()
    n = len(said)
    time.sleep(0.15)
    assert 3 <= n <= 9 and len(said) == n  # about every 50 ms, and nothing after stop()


def test_a_node_stopped_while_it_is_built_has_not_finished(ros_env):
    """130, not 0: a learner stopped in its BC fit or checkpoint load did not reach its budget
    (ppod launch reads a learner's 0 as "frame budget reached")."""
    from ppod_ros.ros.runtime import spin_node

    def interrupted(argv):
        raise KeyboardInterrupt

    assert spin_node(interrupted, ["x"], "test_node") == 130


def test_drops_are_logged_first_then_at_most_once_a_minute_per_kind_and_all_counted():
    from ppod_ros.ros.runtime import LogOnce

    class Logger:
        def __init__(self):
            self.lines = []

        def warning(self, text):
            self.lines.append(text)

    t = [0.0]
    log = Logger()
    drops = LogOnce(log, every=60.0, clock=lambda: t[0])
    for i in range(100):
        t[0] = i * 1.0
        drops("nan", f"step {i}")
    drops("stale", "other kind")
    assert drops.counts == {"nan": 100, "stale": 1}
    assert [line.split(":")[1].strip().split(" (")[0] for line in log.lines] == ["step 0", "step 60", "other kind"]
    assert "59 more since the last line" in log.lines[1]
