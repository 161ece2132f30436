"""learner_node as a real process on a camera task: pairing by key, malformed input dropped and
logged once per kind, duplicates answered again, the node keeps running."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros


def test_learner_pairs_rejects_malformed_and_answers_duplicates(node_procs, ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    from ppod_ros.core.protocol import StepMsg
    from ppod_ros.ros import codecs as rc
    from ppod_ros.ros.topics import qos

    learner = node_procs(
        "learner_node.node",
        "-p",
        "env_id:=ppod_ros/MemoryCue-v0",
        "-p",
        "num_envs:=2",
        "-p",
        "algo:=ppo",
        "-p",
        "ppo.num_steps:=64",
        "-p",
        "log.tensorboard:=false",
        "-p",
        f"run_dir:={tmp_path / 'run'}",
        "-p",
        "ros.diagnostics_period:=0.2",
        "-p",
        "torch_threads:=1",
    )
    n = ros_node.node
    img_pub = n.create_publisher(Image, "/env0/camera/image_raw", qos("training"))
    step_pub = n.create_publisher(Float64MultiArray, "/env0/step", qos("training"))
    actions = []
    act_sub = n.create_subscription(
        Float64MultiArray,
        "/env0/action",
        lambda m: actions.append((rc.decode_action(m), list(m.data))),
        qos("training"),
    )
    diag = {}

    def on_diag(m):
        for st in m.status:
            if st.name == "ppod/learner_node":
                diag.update({kv.key: kv.value for kv in st.values})

    n.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos("diagnostics"))
    ros_node.wait(
        lambda: (
            img_pub.get_subscription_count() and step_pub.get_subscription_count() and act_sub.get_publisher_count()
        ),
        90,
        "the learner's topics to match",
        procs=(learner,),
    )

    uid = 4242
    codec = rc.ObsCodec((36, 36, 3), np.uint8)
    frame = np.zeros((36, 36, 3), np.uint8)
    frame[:, :18, 0] = 255

    def send(t, image=True, record=True, **kw):
        if image:
            img_pub.publish(codec.encode(uid, t, frame))
        if record:
            step_pub.publish(rc.encode_step(StepMsg(uid, t, None, action=None if t == 0 else np.array([1.0]), **kw)))

    send(0)
    a0, _ = ros_node.wait(lambda: actions and actions[-1], 30, "the answer to s_0", procs=(learner,))
    assert a0.key == (uid, 0) and a0.action.tolist()[0] in (0.0, 1.0) and np.isfinite(a0.value)
    actions.clear()

    small = rc.encode_image(uid, 1, np.zeros((30, 30, 3), np.uint8))
    img_pub.publish(small)  # wrong size
    bgr = codec.encode(uid, 1, frame)
    bgr.encoding = "bgr8"
    img_pub.publish(bgr)  # wrong encoding
    send(1, image=False, reward=float("nan"))  # NaN reward
    bad = rc.encode_step(StepMsg(uid, 1, None, action=np.array([1.0])))
    bad.data[6] = 5.0  # action outside Discrete(2)
    step_pub.publish(bad)
    send(7)  # complete, but does not follow the pending step (uid, 0)
    send(1)  # the valid step
    a1, data1 = ros_node.wait(lambda: actions and actions[-1], 30, "the answer to s_1", procs=(learner,))
    assert [a.key for a, _ in actions] == [(uid, 1)]
    send(1)  # a re-published step: the same answer again
    ros_node.wait(lambda: len(actions) >= 2, 10, "the repeated answer", procs=(learner,))
    assert actions[1][1] == data1

    want = ("dropped/size", "dropped/encoding", "dropped/nan", "dropped/range", "dropped/learner_step")
    ros_node.wait(lambda: all(k in diag for k in want), 10, lambda: f"drop counters in /diagnostics (have {diag})")
    assert int(diag["duplicates"]) >= 1
    assert learner.alive()
    out = learner.output()
    for kind in ("size", "encoding", "nan", "range"):
        assert out.count(f"dropped ({kind})") == 1, out


@pytest.mark.parametrize("algo", ["ppo", "bc"])
def test_inference_only_learner_drives_the_slots_and_writes_nothing(node_procs, ros_node, tmp_path, algo):
    """``-p ros.train:=false``: the learner node serves its run's policy (``checkpoint.pt``, or a BC
    run's ``bc_model.pt``) through the same topics (the replay node records the episodes as live
    ones), trains nothing and writes nothing."""
    import time

    from diagnostic_msgs.msg import DiagnosticArray

    from ppod_ros.core.config import load_config
    from ppod_ros.ros.topics import qos
    from ppod_ros.trainer import train

    root = Path(__file__).resolve().parents[1]
    run = tmp_path / "trained"
    cfg = load_config(
        root / "config" / "test_corridor.yaml",
        [
            f"run_dir={run}",
            f"algo={algo}",
            *(["demo_dir="] if algo == "ppo" else ["bc.epochs=2", "bc.eval_episodes=1"]),
            "num_envs=2",
            "ppo.num_steps=32",
            "total_frames=128",
            "log.progress=false",
            "log.tensorboard=false",
        ],
    )
    train(cfg)
    assert (run / ("checkpoint.pt" if algo == "ppo" else "bc_model.pt")).is_file()
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    common = [
        "-p",
        "env_id:=ppod_ros/Corridor-v0",
        "-p",
        "num_envs:=2",
        "-p",
        f"run_dir:={run}",
        "-p",
        "ros.diagnostics_period:=0.2",
    ]
    episodes = []

    def on_diag(msg):
        for st in msg.status:
            if st.name.endswith("replay_node"):
                episodes.append(int({kv.key: kv.value for kv in st.values}["live_episodes"]))

    ros_node.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos("diagnostics"))
    sim = node_procs("sim_node.node", *common, "-p", "algo:=ppo")
    replay = node_procs(
        "replay_node.node",
        *common,
        "-p",
        "algo:=ppo",
        "-p",
        "replay.save_every_episodes:=0",
        "-p",
        "ros.save_every_s:=0.0",
        "-p",
        f"run_dir:={tmp_path / 'replay_run'}",
    )
    learner = node_procs("learner_node.node", *common, "-p", f"algo:={algo}", "-p", "ros.train:=false")
    learner.wait_for_output("inference only", 60)
    assert ("bc_model.pt" in learner.output()) == (algo == "bc")
    ros_node.wait(lambda: episodes and episodes[-1] >= 5, 120, "five live episodes", procs=(sim, replay, learner))
    assert learner.alive()  # inference has no frame budget
    time.sleep(0.5)
    assert learner.stop() == 0
    after = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    assert after == before  # no checkpoint, summary or TensorBoard file written or touched
    assert "update 1" not in learner.output()
