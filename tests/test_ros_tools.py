"""``ppod topic`` / ``ppod node`` against a running sim_node (real processes, real DDS)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

pytestmark = pytest.mark.ros


def test_topic_and_node_tools(node_procs, ros_node, ros_env, ros_domain):
    from std_srvs.srv import Trigger

    sim = node_procs(
        "sim_node.node",
        "-p",
        "env_id:=ppod_ros/Corridor-v0",
        "-p",
        "num_envs:=2",
        "-p",
        "ros.diagnostics_period:=0.2",
        "-p",
        "ros.resend_timeout:=0.3",
    )
    reset = ros_node.node.create_client(Trigger, "/env1/reset")
    assert ros_node.call(reset, Trigger.Request(), timeout=60).success  # the step is then re-sent every 0.3 s

    def ppod(*args, timeout=60):
        r = subprocess.run(
            [sys.executable, "-m", "ppod_ros.tools.cli", *args, "--domain-id", str(ros_domain)],
            env=ros_env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert r.returncode == 0, f"ppod {' '.join(args)} -> {r.returncode}\n{r.stdout}\n{r.stderr}"
        return r.stdout

    out = ppod("topic", "list", "-t", "--spin-time", "15")
    assert "/env1/step [std_msgs/msg/Float64MultiArray]" in out
    assert "/diagnostics [diagnostic_msgs/msg/DiagnosticArray]" in out

    out = ppod("topic", "info", "/env1/step", "-v")
    assert "Type: std_msgs/msg/Float64MultiArray" in out and "Publisher count: 1" in out
    assert "Node name: sim_node" in out and "Reliability: RELIABLE" in out and "Endpoint type: PUBLISHER" in out

    out = ppod("topic", "echo", "/env1/step", "--once", "--field", "data")
    values = yaml.safe_load(out.split("---")[0])
    assert values[1] == 0.0 and len(values) == 6  # [uid, t=0, reward, terminated, truncated, logp]

    out = ppod("topic", "echo", "env1/state", "--once")  # relative names resolve to /env1/state
    assert out.startswith("layout:") and "data:" in out and out.rstrip().endswith("---")

    out = ppod("topic", "echo", "/diagnostics", "--once")
    assert "name: ppod/sim_node" in out

    out = ppod("topic", "hz", "/diagnostics", "--duration", "2.5")
    rate = float(out.split("average rate:")[-1].split()[0])
    assert 3.0 < rate < 7.0, out

    # `node list` spins a bounded time for discovery (like `ros2 node list` without a daemon):
    # a node discovered late can be missed by one call, so ask again (at most 3 times)
    for _ in range(3):
        out = ppod("node", "list")
        if "/sim_node" in out.split():
            break
    assert "/sim_node" in out.split() and not any(line.startswith("/_") for line in out.split())

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "topic",
            "info",
            "/no/such/topic",
            "--timeout",
            "0.5",
            "--domain-id",
            str(ros_domain),
        ],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "Unknown topic" in r.stderr
    assert sim.alive()


@pytest.mark.parametrize("executor", ["rclpy", "events"])
def test_cli_session_executors_deliver_raw_messages_and_timers(ros_env, ros_domain, executor):
    """``ppod view --executor``: each executor delivers a raw subscription's bytes and fires timers."""
    from std_msgs.msg import Float64MultiArray

    from ppod_ros.tools.topic_tools import CliSession

    s = CliSession(ros_domain, node_name=f"_exec_{executor}", executor=executor)
    try:
        got, ticks = [], []
        s.node.create_subscription(Float64MultiArray, "exec_probe", got.append, 10, raw=True)
        pub = s.node.create_publisher(Float64MultiArray, "exec_probe", 10)
        s.node.create_timer(0.02, lambda: (ticks.append(1), pub.publish(Float64MultiArray(data=[2.5]))))
        s.wait_for(lambda: len(got) >= 3, 10.0)
        assert len(ticks) >= 3 and len(got) >= 3 and all(isinstance(b, bytes) for b in got)
    finally:
        s.close()
    with pytest.raises(ValueError, match="executor 'threads'"):
        CliSession(ros_domain, executor="threads")
