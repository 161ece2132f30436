"""The launcher and the whole stack as real processes: clean start/stop with prefixed logs, and
PPO+D learning the Corridor through ROS while sim_node is killed (-9) mid-episode and respawned."""

from __future__ import annotations

import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest
from conftest import ppod_launch  # tests/ is on the path

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "test_corridor.yaml"
DEMOS = REPO / "ppod_ros" / "data" / "demos" / "corridor"


def _launch(node_procs, ros_domain, run_dir, *extra):
    sets = [f"demo_dir={DEMOS}", "log.tensorboard=false", "ros.resend_timeout=0.5", "ros.lost_timeout=2.5"]
    return ppod_launch(node_procs, CONFIG, ros_domain, run_dir, *extra, sets=sets)


def _pids(out: str) -> dict[str, int]:
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"started (\w+) \(pid (\d+)\)", out)}


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie is gone too
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def test_launch_starts_and_stops_the_stack(node_procs, ros_env, ros_domain, tmp_path):
    run_dir = tmp_path / "run"
    launch = _launch(node_procs, ros_domain, run_dir, "--frames", "100000000")
    out = launch.wait_for_output("update 1:", 120)
    pids = _pids(out)
    assert set(pids) == {"sim_node", "replay_node", "learner_node"}
    os.killpg(launch.pid, signal.SIGINT)  # Ctrl-C
    assert launch.proc.wait(60) == 0
    out = launch.output()
    for name in pids:
        assert re.search(rf"^\[{name}\] +\[INFO\]", out, re.M), f"no prefixed log line of {name}:\n{out[-3000:]}"
        # the learner stopped short of its budget says so (130), the others' end is being stopped
        code = "stopped by a signal before its end, exit code 130" if name == "learner_node" else "exit code 0"
        assert f"{name} stopped ({code})" in out, out[-3000:]
        assert _gone(pids[name])
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in out and f"ROS_DOMAIN_ID={ros_domain}" in out
    assert "replay store saved" in out and (run_dir / "replay").is_dir()
    assert (run_dir / "checkpoint.pt").exists() and (run_dir / "launch_params.yaml").exists()
    assert (run_dir / "logs" / "learner_node.log").read_text().strip()


def test_stack_learns_corridor_and_survives_a_killed_sim(node_procs, ros_env, ros_domain, tmp_path):
    from ppod_ros.algo.replay import ReplayStore
    from ppod_ros.core.config import ReplayConfig

    run_dir = tmp_path / "run"
    # lost_timeout 30 s: only the replay node's watch of the step topics' publishers (a restarted
    # sim has new endpoint GIDs) can end the killed sim's episodes before the respawn is in use
    launch = _launch(
        node_procs,
        ros_domain,
        run_dir,
        "--frames",
        "30000",
        "--respawn",
        "--set",
        "ros.respawn_delay=0.5",
        "--set",
        "ros.lost_timeout=30",
    )
    out = launch.wait_for_output("update 3:", 180)
    sim_pid = _pids(out)["sim_node"]
    os.kill(sim_pid, signal.SIGKILL)  # mid-episode: 8 slots are stepping
    launch.wait_for_output("sim_node died (killed by SIGKILL", 30)
    launch.wait_for_output("respawning sim_node", 30)
    launch.wait_for_output("a restarted simulator serves the slot", 30)
    assert launch.proc.wait(420) == 0, launch.output()[-4000:]
    out = launch.output()
    assert "source lost mid-episode" not in out, out[-4000:]
    assert "learner_node finished (frame budget reached)" in out

    import json

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] >= 30000
    assert summary["replay/lost_episodes"] >= 1
    # learned: the live success rate over the last episodes (a random policy: ~1e-6)
    assert summary["replay/success_rate"] >= 0.8, summary.get("history", [])[-3:]

    store = ReplayStore.load(run_dir / "replay", ReplayConfig(rho=0.1, phi=0.0))
    eps = store.dr_episodes() + store.dv_episodes()
    assert len(eps) > 1
    for ep in eps:  # whole episodes only: every one ends with an end flag, nothing partial
        T = len(ep)
        assert ep.obs.shape[0] == T + 1 and (ep.terminated[-1] or ep.truncated[-1])
        assert not (ep.terminated[:-1].any() or ep.truncated[:-1].any())
        if ep.meta.get("source") == "live":
            assert ep.ret == 1.0 and np.isfinite(ep.values[:-1]).mean() > 0.9


def test_stack_survives_a_killed_learner_and_replay_node_at_random_points(node_procs, ros_env, ros_domain, tmp_path):
    """kill -9 of the learner, then of the replay node, each at a random point of training: both are
    respawned, resume from what they saved, and the run still learns and reaches its frame budget."""
    import json
    import random
    import time

    rng = random.Random()
    seed = rng.randrange(10**6)
    rng.seed(seed)
    print(f"random seed {seed}")  # shown with a failure at any step, not only at the final asserts
    run_dir = tmp_path / "run"
    launch = _launch(
        node_procs,
        ros_domain,
        run_dir,
        "--frames",
        "30000",
        "--respawn",
        "--set",
        "ros.respawn_delay=0.5",
        "--set",
        "log.checkpoint_every=2",
    )
    out = launch.wait_for_output("update 2:", 180)
    for victim, after in (("learner_node", "update 4:"), ("replay_node", "update 8:")):
        out = launch.wait_for_output(after, 240)
        time.sleep(rng.uniform(0.0, 2.0))
        pid = _pids(launch.output())[victim]
        os.kill(pid, signal.SIGKILL)
        launch.wait_for_output(f"{victim} died (killed by SIGKILL", 30)
        launch.wait_for_output(f"respawning {victim}", 30)
    assert launch.proc.wait(420) == 0, f"random seed {seed}\n" + launch.output()[-4000:]
    out = launch.output()
    assert "resumed from" in out and "resumed the replay store" in out, out[-4000:]
    assert "learner_node finished (frame budget reached)" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] >= 30000
    assert summary["replay/success_rate"] >= 0.8, (seed, summary.get("history", [])[-3:])


def test_a_killed_replay_node_loses_no_success(node_procs, ros_env, ros_domain, ros_node, tmp_path):
    """Every success the replay node has counted (reported on /diagnostics) is on disk when it is
    killed -9: a success joins D_R durably (fsync'd) before the next episode is decided."""
    from diagnostic_msgs.msg import DiagnosticArray

    from ppod_ros.algo.replay import ReplayStore
    from ppod_ros.ros.topics import qos

    reported = []

    def on_diag(msg):
        for st in msg.status:
            if st.name.endswith("replay_node"):
                values = {kv.key: kv.value for kv in st.values}
                reported.append(int(values["dr_added"]))

    ros_node.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos("diagnostics"))
    run_dir = tmp_path / "run"
    launch = _launch(node_procs, ros_domain, run_dir, "--frames", "100000000", "--set", "ros.diagnostics_period=0.2")
    out = launch.wait_for_output("update 1:", 120)
    pid = _pids(out)["replay_node"]
    ros_node.wait(lambda: reported and reported[-1] >= 3, 180, "three successes in D_R", procs=(launch,))
    os.kill(pid, signal.SIGKILL)
    counted = reported[-1]
    on_disk = ReplayStore.load(run_dir / "replay")
    assert on_disk.counters["dr_added"] >= counted >= 3
    live = [ep for ep in on_disk.dr_episodes() if ep.meta.get("source") == "live"]
    assert len(live) >= min(counted, on_disk.dr_max - len(on_disk.demos()))
    os.killpg(launch.pid, signal.SIGINT)
    launch.proc.wait(60)


def test_an_update_longer_than_slot_timeout_loses_no_episode(node_procs, ros_env, ros_domain, tmp_path):
    """The learner's thread answers no slot during a PPO update, which on a full arena and a busy
    machine can pass ros.slot_timeout (60 s); it says so on /diagnostics, and the replay node
    waits. Here: updates of about 7-15 s against a slot_timeout of 2.5 s (which still has to cover
    a slot held while the others fill their share, before the update starts)."""
    run_dir = tmp_path / "run"
    slow = ["ppo.epochs=600", "ppo.num_minibatches=16", "ros.slot_timeout=2.5"]
    launch = _launch(node_procs, ros_domain, run_dir, "--frames", "3072", *(a for s in slow for a in ("--set", s)))
    assert launch.proc.wait(300) == 0, launch.output()[-4000:]
    out = launch.output()
    assert "learner_node finished (frame budget reached)" in out
    assert "source lost mid-episode" not in out and "abandoned" not in out, out[-4000:]
    import json

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] >= 3072 and summary.get("replay/lost_episodes", 0) == 0
