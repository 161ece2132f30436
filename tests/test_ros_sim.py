"""sim_node as a real process on DDS: lockstep, reset service, remapping, parameter files,
malformed input, re-publication of unanswered steps."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from ppod_ros.core.sessions.pairing import StepPairer

pytestmark = pytest.mark.ros


def _params_file(tmp_path, **ros):
    doc = {
        "/**": {
            "ros__parameters": {
                "env_id": "ppod_ros/Corridor-v0",
                "num_envs": 2,
                "seed": 3,
                "env_kwargs": {"max_steps": 6},
                "ros": {"resend_timeout": 0.5, "diagnostics_period": 0.2, **ros},
            }
        }
    }
    path = tmp_path / "sim_params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_sim_lockstep_remap_params_and_malformed_input(node_procs, ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from ppod_ros.core.protocol import ActionMsg
    from ppod_ros.ros import codecs as rc
    from ppod_ros.ros.topics import qos

    sim = node_procs(
        "sim_node.node", "--params-file", _params_file(tmp_path), "-r", "__ns:=/robot", "-p", "ros.slot_prefix:=slot"
    )
    n = ros_node.node
    codec = rc.ObsCodec((12,), np.float32)
    pairer = StepPairer()
    steps = []

    def on_state(m):
        s = pairer.add_obs(1, *codec.decode(m))
        if s is not None:
            steps.append(s)

    def on_step(m):
        s = pairer.add_record(1, rc.decode_step(m))
        if s is not None:
            steps.append(s)

    diag = {}

    def on_diag(m):
        for st in m.status:
            if st.name == "ppod/sim_node":
                diag.update({kv.key: kv.value for kv in st.values})

    subs = [
        n.create_subscription(Float64MultiArray, "/robot/slot1/state", on_state, qos("training")),
        n.create_subscription(Float64MultiArray, "/robot/slot1/step", on_step, qos("training")),
        n.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos("diagnostics")),
    ]
    pub = n.create_publisher(Float64MultiArray, "/robot/slot1/action", qos("training"))
    reset = n.create_client(Trigger, "/robot/slot1/reset")
    assert reset.wait_for_service(timeout_sec=30.0), sim.output()
    ros_node.wait(
        lambda: pub.get_subscription_count() > 0 and all(s.get_publisher_count() > 0 for s in subs[:2]),
        15,
        "the sim's topics to match",
    )
    names = {name for name, _ in n.get_topic_names_and_types()}
    assert "/robot/slot0/step" in names and not any(x.startswith("/env") for x in names)  # remapped

    resp = ros_node.call(reset, Trigger.Request())
    assert resp.success, resp.message
    uid = int(resp.message)
    first = ros_node.wait(lambda: steps and steps[-1], 10, "s_0")
    assert first.key == (uid, 0) and first.action is None and first.obs.shape == (12,)
    steps.clear()

    def send(t, action, logp=-1.25, episode=uid, size=None):
        a = ActionMsg(episode, t, np.atleast_1d(np.asarray(action, dtype=float)), logp, 0.5)
        pub.publish(rc.encode_action(a))

    send(0, 1)
    s1 = ros_node.wait(lambda: steps and steps[-1], 10, "s_1")
    assert s1.key == (uid, 1) and s1.action.tolist() == [1.0] and s1.logp == -1.25  # the echo
    steps.clear()

    # malformed input: each kind is dropped (and logged once), the slot stays at t = 1
    send(1, float("nan"))  # nan
    send(1, 9)  # range
    send(1, [1, 2])  # size
    send(4, 1)  # not pending
    send(1, 1, episode=uid + 1 if uid < 2**31 - 2 else 5)  # another source's episode: ignored
    send(0, 1)  # a duplicate answer: ignored
    bad = Float64MultiArray()
    bad.data = [float(uid), 1.0]  # header too short
    pub.publish(bad)
    send(1, 2)
    s2 = ros_node.wait(lambda: steps and steps[-1], 10, "s_2")
    assert [s.key for s in steps] == [(uid, 2)] and s2.action.tolist() == [2.0]

    # an unanswered step is re-published (same key) after ros.resend_timeout
    ros_node.wait(lambda: len(steps) >= 2, 5, "the re-published s_2")
    assert {s.key for s in steps} == {(uid, 2)}

    # env_kwargs from the params file: the episode is truncated at max_steps = 6
    t = 2
    while True:
        steps.clear()
        send(t, 0)
        s = ros_node.wait(lambda: steps and steps[-1], 10, f"s_{t + 1}")
        t = s.t
        if s.done:
            break
    assert s.t == 6 and s.truncated and not s.terminated
    send(6, 0)  # the answer to the final step: accepted quietly
    send(7, 0)  # nothing pending any more

    want = ("dropped/nan", "dropped/range", "dropped/size", "dropped/not_pending")
    ros_node.wait(
        lambda: all(k in diag for k in want) and diag["dropped/not_pending"] == "2",
        10,
        f"drop counters in /diagnostics (have {diag})",
    )
    assert int(diag["resends"]) >= 1
    assert sim.alive()
    out = sim.output()
    for kind in ("nan", "range", "size", "not_pending"):
        assert out.count(f"dropped ({kind})") == 1, out


def test_sim_rejects_unknown_parameter(node_procs, tmp_path):
    sim = node_procs("sim_node.node", "-p", "env_id:=ppod_ros/Corridor-v0", "-p", "ppo.clipp:=0.1")
    assert sim.proc.wait(60) == 2
    assert "ppo.clipp" in sim.output()


def test_sim_realtime_teleop_on_cmd_vel(node_procs, ros_node):
    pytest.importorskip("pybullet")
    import time

    from geometry_msgs.msg import Twist
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from ppod_ros.envs.teleop import twist_to_action
    from ppod_ros.ros import codecs as rc
    from ppod_ros.ros.topics import qos

    sim = node_procs(
        "sim_node.node",
        "-p",
        "env_id:=ppod_ros/OneBoxEasyMini-v0",
        "-p",
        "num_envs:=1",
        "-p",
        "ros.mode:=realtime",
        "-p",
        "ros.rate_hz:=20.0",
        "-p",
        "ros.preview_hz:=5.0",
    )
    n = ros_node.node
    steps, previews = [], []
    sub = n.create_subscription(
        Float64MultiArray, "/env0/step", lambda m: steps.append((time.monotonic(), rc.decode_step(m))), qos("training")
    )
    n.create_subscription(Image, "/env0/camera/preview", previews.append, qos("preview"))
    pub = n.create_publisher(Twist, "/env0/cmd_vel", 10)  # a plain reliable tele-op publisher
    reset = n.create_client(Trigger, "/env0/reset")
    assert ros_node.call(reset, Trigger.Request(), timeout=60).success
    ros_node.wait(
        lambda: pub.get_subscription_count() and sub.get_publisher_count(), 20, "cmd_vel to match", procs=(sim,)
    )
    tw = Twist()
    tw.linear.x, tw.angular.z = 1.0, 0.5  # forward + left
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0:
        pub.publish(tw)
        ros_node.spin(0.05)
    moving = [s for _, s in steps if s.t > 0]
    assert len(moving) >= 20, len(moving)  # ~20 Hz for 2 s
    assert {int(s.action[0]) for s in moving[-10:]} == {twist_to_action(1.0, 0.5)}
    assert all(s.logp == 0.0 for s in moving)
    stamps = [t for t, s in steps if s.t > 0][-10:]
    assert 0.02 < (stamps[-1] - stamps[0]) / 9 < 0.1  # the fixed rate, not as fast as possible
    assert previews and previews[-1].height == 64 and previews[-1].encoding == "rgb8"
