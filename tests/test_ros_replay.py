"""replay_node + sim_node as real processes: live and replayed episodes on the same topics with the
same types, recording into D_R / D_V with the learner's values, demo bags of another task rejected."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from ppod_ros.core.sessions.pairing import StepPairer

pytestmark = pytest.mark.ros

ENV = "ppod_ros/Corridor-v0"


def _demo_dir(tmp_path):
    from ppod_ros.envs.scripted import make_demos
    from ppod_ros.io.bags import write_episode

    d = tmp_path / "demos"
    d.mkdir()
    demo = make_demos(ENV, n=1, reset_options={"start": 0})[0]
    write_episode(d / "corridor_demo.mcap", demo)
    other = make_demos("ppod_ros/MemoryCueVector-v0", n=1)[0]
    write_episode(d / "other_task.mcap", other)
    return d, demo


def test_replayed_episode_looks_like_a_live_one(node_procs, ros_node, tmp_path):
    from std_msgs.msg import Float64MultiArray

    from ppod_ros.algo.replay import ReplayStore
    from ppod_ros.core.config import ReplayConfig
    from ppod_ros.core.protocol import ActionMsg
    from ppod_ros.ros import codecs as rc
    from ppod_ros.ros.topics import TOPICS, qos

    demo_dir, demo = _demo_dir(tmp_path)
    run_dir = tmp_path / "run"
    params = tmp_path / "params.yaml"
    params.write_text(
        yaml.safe_dump(
            {
                "/**": {
                    "ros__parameters": {
                        "env_id": ENV,
                        "num_envs": 1,
                        "seed": 1,
                        "algo": "ppod",
                        "demo_dir": str(demo_dir),
                        "run_dir": str(run_dir),
                        "replay": {"rho": 0.5, "phi": 0.25},
                        "ros": {"resend_timeout": 0.5, "diagnostics_period": 0.5},
                    }
                }
            }
        )
    )
    sim = node_procs("sim_node.node", "--params-file", params)
    replay = node_procs("replay_node.node", "--params-file", params)

    n = ros_node.node
    codec = rc.ObsCodec((12,), np.float32)
    pairer = StepPairer()
    episodes: dict[int, list] = {}
    order: list[int] = []
    pub = n.create_publisher(Float64MultiArray, "/env0/action", qos("training"))
    rng = np.random.default_rng(12345)  # not 0: that is the Corridor layout's own seed
    answered = set()

    def handle(step):
        if step is None or step.key in answered:
            return
        answered.add(step.key)
        if step.t == 0:
            order.append(step.episode)
        episodes.setdefault(step.episode, []).append(step)
        a = ActionMsg(step.episode, step.t, np.array([float(rng.integers(0, 4))]), -1.386, 0.01 * step.t)
        pub.publish(rc.encode_action(a))

    _subs = [  # kept for the test's lifetime
        n.create_subscription(
            Float64MultiArray, "/env0/state", lambda m: handle(pairer.add_obs(0, *codec.decode(m))), qos("training")
        ),
        n.create_subscription(
            Float64MultiArray, "/env0/step", lambda m: handle(pairer.add_record(0, rc.decode_step(m))), qos("training")
        ),
    ]

    def is_replay(steps):
        return (
            len(steps) == len(demo) + 1
            and all(s.logp == 0.0 for s in steps[1:])
            and np.array_equal(np.stack([s.obs for s in steps]), demo.obs)
            and np.array_equal(np.stack([s.action for s in steps[1:]]), demo.actions)
        )

    def finished():
        done = [u for u in order if episodes[u][-1].done]
        kinds = {is_replay(episodes[u]) for u in done}
        return len(done) >= 3 and kinds == {True, False}

    ros_node.wait(
        finished,
        90,
        lambda: f"a replayed and a live episode (got {[len(episodes[u]) for u in order]}):\n{replay.output()[-3000:]}",
        procs=(sim, replay),
    )

    # the same topics, the same types, whoever publishes: the sim and the replay node
    for key in ("state", "step"):
        name = "/env0/" + TOPICS[key].name
        infos = n.get_publishers_info_by_topic(name)
        assert {i.node_name for i in infos} >= {"sim_node", "replay_node"}, infos
        assert {i.topic_type for i in infos} == {TOPICS[key].type}
    live = [u for u in order if episodes[u][-1].done and not is_replay(episodes[u])]
    assert all(s.logp == -1.386 for s in episodes[live[0]][1:])  # the sim echoes the learner's logp

    # malformed input to the replay node: dropped, logged once, the node keeps serving
    bad = Float64MultiArray()
    bad.data = [float(order[-1]), 1.0, float("nan"), 0.0]
    pub.publish(bad)
    before = len(order)
    ros_node.wait(lambda: len(order) > before + 1, 60, "more episodes after the malformed message", procs=(sim, replay))
    assert replay.alive() and sim.alive()

    assert replay.stop() == 0
    out = replay.output()
    assert "rejected demonstration" in out and "other_task.mcap" in out, out
    assert out.count("dropped (nan)") == 1, out
    store = ReplayStore.load(run_dir / "replay", ReplayConfig(rho=0.5, phi=0.25))
    s = store.stats()
    assert s["n_demos"] == 1 and s["dv_size"] >= 1
    for ep in store.dv_episodes():  # live failures, recorded with the learner's values
        assert ep.meta["source"] == "live" and (ep.terminated[-1] or ep.truncated[-1])
        assert np.allclose(ep.values[:-1], 0.01 * np.arange(len(ep)), equal_nan=True)
        assert np.all(ep.logps == -1.386)


def test_the_replay_node_logs_each_severity_its_session_asks_for(ros_env, ros_domain, tmp_path):
    """The session logs info, warnings and errors through one port; rclpy refuses a second severity
    from one call site, which once took the node down at its first warning after an info line."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from replay_node.node import ReplayNode

    repo = Path(__file__).resolve().parents[1]
    args = ["replay_node", "--ros-args", "--params-file", str(repo / "config" / "test_corridor.yaml")]
    args += ["-p", f"run_dir:={tmp_path / 'run'}", "-p", f"demo_dir:={repo / 'ppod_ros/data/demos/corridor'}"]
    rclpy.init(args=args, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = ReplayNode(args)
        for level in ("info", "warning", "error", "info", "warning"):
            node.log(level, f"a {level} line from the session")
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
