"""Demonstration capture (``ppod demos record``): the writer, the keyboard map and the scripted
tele-operator's shadow env without DDS, then the whole path over ROS against a realtime sim_node."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppod_ros.algo.sources import LiveSlot
from ppod_ros.core.config import load_config
from ppod_ros.core.protocol import ActionMsg
from ppod_ros.io.bags import read_episode
from ppod_ros.tools.capture import KEY_BINDINGS, DemoWriter, ShadowTeleop, key_to_twist

ROOT = Path(__file__).resolve().parents[1]
MINI = str(ROOT / "config" / "one_box_easy_mini.yaml")


def _corridor_steps(solve: bool, seed: int = 0):
    import gymnasium as gym

    import ppod_ros.envs  # noqa: F401

    env = gym.make("ppod_ros/Corridor-v0")
    slot = LiveSlot(env, seed=seed)
    msgs = [slot.start()]
    rng = np.random.default_rng(seed)
    while not slot.done:
        a = env.unwrapped.correct_action() if solve else int(rng.integers(env.action_space.n))
        msgs.append(slot.step(ActionMsg(*slot.pending_key, np.array([a], dtype=np.float64), 0.0, float("nan"))))
    env.close()
    return msgs


def test_writer_keeps_successes_under_the_first_free_name(tmp_path):
    (tmp_path / "demo_000.mcap").write_bytes(b"a bag of someone else's")
    w = DemoWriter(tmp_path, "corridor", meta={"env_id": "ppod_ros/Corridor-v0"})
    msgs = _corridor_steps(solve=True)
    results = [w.on_step(m) for m in msgs]
    assert all(r is None for r in results[:-1])
    ep, path = results[-1]
    assert path == tmp_path / "demo_001.mcap"  # demo_000 existed: nothing is overwritten
    assert (tmp_path / "demo_000.mcap").read_bytes() == b"a bag of someone else's"
    back = read_episode(path, expect_task="corridor")
    assert ep.success and back.success and back.meta["source"] == "teleop"
    assert np.array_equal(back.obs, np.stack([m.obs for m in msgs]))
    assert np.array_equal(back.actions[:, 0], [m.action[0] for m in msgs[1:]])
    assert np.array_equal(back.rewards, [m.reward for m in msgs[1:]])
    assert w.kept == [path] and w.finished == 1 and w.successes == 1


def test_writer_drops_failures_unless_asked(tmp_path):
    msgs = _corridor_steps(solve=False, seed=1)
    w = DemoWriter(tmp_path / "a", "corridor")
    ep, path = [r for r in map(w.on_step, msgs) if r is not None][0]
    assert not ep.success and path is None and not (tmp_path / "a").exists()
    w = DemoWriter(tmp_path / "b", "corridor", keep_failures=True)
    _, path = [r for r in map(w.on_step, msgs) if r is not None][0]
    assert path is not None and not read_episode(path).success


def test_keyboard_layout_maps_to_the_arena_actions():
    from ppod_ros.envs.teleop import twist_to_action

    # action = 3 * move + turn (move: none 0, forward 1, backward 2; turn: none 0, right 1, left 2)
    expected = {"k": 0, " ": 0, "l": 1, "j": 2, "i": 3, "o": 4, "u": 5, ",": 6, "m": 7, ".": 8}
    assert set(expected) == set(KEY_BINDINGS)
    for key, action in expected.items():
        assert twist_to_action(*key_to_twist(key, speed=0.5, turn=2.0)) == action, key
    assert key_to_twist("I") == key_to_twist("i")
    assert key_to_twist("x") is None and key_to_twist("\x1b") is None


def _drive(cfg, shadow, slot_seed):
    """A stand-in simulator (LiveSlot on its own env) driven by the shadow's twists, as sim_node's
    realtime mode would be with no missed deadline."""
    from ppod_ros.envs.teleop import twist_to_action
    from ppod_ros.experiment import make_env

    env = make_env(cfg)
    slot = LiveSlot(env, seed=slot_seed)
    msg = slot.start()
    msgs = [msg]
    while True:
        twist = shadow.on_step(msg)
        if twist is None:
            break
        a = twist_to_action(*twist)
        msg = slot.step(ActionMsg(*slot.pending_key, np.array([a], dtype=np.float64), 0.0, float("nan")))
        msgs.append(msg)
    env.close()
    return msgs


def test_shadow_teleop_reproduces_the_shipped_demo_and_detects_a_different_sim():
    pytest.importorskip("pybullet")
    cfg = load_config(MINI)
    demo = read_episode(ROOT / "ppod_ros/data/demos/one_box_easy_mini/demo_000.mcap")
    assert demo.meta["seed"] == cfg.seed * 1000  # slot 0 of a fresh simulator
    shadow = ShadowTeleop(cfg, slot=0)
    msgs = _drive(cfg, shadow, slot_seed=cfg.seed * 1000)
    shadow.close()
    assert msgs[-1].terminated and msgs[-1].reward > 0
    assert np.array_equal([m.action[0] for m in msgs[1:]], demo.actions[:, 0])
    assert np.array_equal(np.stack([m.obs for m in msgs]), demo.obs)

    shadow = ShadowTeleop(cfg, slot=0)
    with pytest.raises(RuntimeError, match="differs from the simulator"):
        _drive(cfg, shadow, slot_seed=12345)  # a simulator seeded otherwise
    shadow.close()


def test_record_refuses_bad_arguments(ros_env, tmp_path):  # ros_env: a private domain, should DDS start
    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "ppod_ros.tools.cli", "demos", "record", *args],
            capture_output=True,
            text=True,
            timeout=120,
        )

    r = run(
        "--config", str(ROOT / "config" / "sparse_lunar_lander.yaml"), "--out", str(tmp_path), "--teleop", "scripted"
    )
    assert r.returncode == 2 and "arena tasks only" in r.stderr
    r = run("--config", str(ROOT / "config" / "nope.yaml"), "--out", str(tmp_path))
    assert r.returncode == 2 and "no such config file" in r.stderr
    r = run("--config", MINI, "--out", str(tmp_path), "--teleop", "keyboard")
    assert r.returncode == 2 and "needs a terminal" in r.stderr  # stdin is not a TTY here
    assert not any(tmp_path.iterdir())
    # an --out that cannot take bags is refused before any episode is driven (none is lost at its end)
    (tmp_path / "a_file").write_text("x")
    r = run("--config", MINI, "--out", str(tmp_path / "a_file"), "--teleop", "none", "--timeout", "2")
    assert r.returncode == 2 and "cannot write demonstrations" in r.stderr and "Traceback" not in r.stderr
    # a bad domain id: one line, no traceback (it is refused before rclpy starts)
    r = run("--config", MINI, "--out", str(tmp_path / "d"), "--teleop", "none", "--domain-id", "999")
    assert r.returncode == 2 and "domain id" in r.stderr and "Traceback" not in r.stderr


def test_record_gives_the_terminal_back_as_it_was_when_it_cannot_start(ros_env, tmp_path):
    """The keyboard tele-op switches the terminal to cbreak (no echo) only once everything else has
    started: a start that fails leaves the user's shell echoing."""
    import os
    import pty
    import termios

    leader, follower = pty.openpty()
    try:
        echo_before = termios.tcgetattr(follower)[3] & termios.ECHO
        assert echo_before
        r = subprocess.run(
            [sys.executable, "-m", "ppod_ros.tools.cli", "demos", "record", "--config", MINI]
            + ["--out", str(tmp_path / "d"), "--teleop", "keyboard", "--domain-id", "999"],
            stdin=follower,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2 and "domain id" in r.stderr and "Traceback" not in r.stderr
        assert termios.tcgetattr(follower)[3] & termios.ECHO == echo_before
    finally:
        os.close(leader)
        os.close(follower)


@pytest.mark.ros
def test_record_over_ros_with_the_scripted_teleop(node_procs, ros_env, ros_domain, tmp_path):
    """sim_node in realtime mode, driven on cmd_vel by the recorder's scripted tele-operator: two
    successful demonstrations, valid bags, and the recorded actions replayed in-process from the
    recorded seed give the recorded observations."""
    pytest.importorskip("pybullet")
    from ppod_ros.experiment import make_env

    sim = node_procs(
        "sim_node.node",
        "--params-file",
        MINI,
        "-p",
        "num_envs:=1",
        "-p",
        "ros.mode:=realtime",
        "-p",
        "ros.rate_hz:=10.0",
    )
    out = tmp_path / "captured"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "demos",
            "record",
            "--config",
            MINI,
            "--out",
            str(out),
            "--teleop",
            "scripted",
            "--n",
            "2",
            "--pause",
            "0.2",
            "--timeout",
            "60",
            "--domain-id",
            str(ros_domain),
        ],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, f"{r.stdout}\n{r.stderr}\n{sim.output()}"
    assert "2 episode(s) written" in r.stdout
    bags = sorted(out.glob("demo_*.mcap"))
    assert [b.name for b in bags] == ["demo_000.mcap", "demo_001.mcap"]
    cfg = load_config(MINI)
    eps = [read_episode(b, expect_task="one_box_easy_mini") for b in bags]
    assert all(ep.success and ep.meta["source"] == "teleop" for ep in eps)
    assert eps[0].meta["seed"] == 0 and "seed" not in eps[1].meta  # only a fresh env's first reset has one
    env = make_env(cfg)
    obs, _ = env.reset(seed=eps[0].meta["seed"])
    replayed = [obs]
    for a in eps[0].actions[:, 0]:
        replayed.append(env.step(int(a))[0])
    env.close()
    assert np.array_equal(np.stack(replayed), eps[0].obs)


@pytest.mark.ros
def test_record_without_a_simulator_gives_up_with_a_message(ros_env, ros_domain, tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "demos",
            "record",
            "--config",
            MINI,
            "--out",
            str(tmp_path),
            "--teleop",
            "none",
            "--timeout",
            "2",
            "--domain-id",
            str(ros_domain),
        ],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "no simulator answers env0/reset" in r.stdout
    assert not any(tmp_path.iterdir())


@pytest.mark.ros
def test_record_against_a_lockstep_sim_stops_with_a_hint(node_procs, ros_env, ros_domain, tmp_path):
    """A simulator in lockstep mode publishes s_0 and then waits for an action that never comes."""
    node_procs("sim_node.node", "-p", "env_id:=ppod_ros/Corridor-v0", "-p", "num_envs:=1")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "demos",
            "record",
            "--config",
            str(ROOT / "config" / "test_corridor.yaml"),
            "--out",
            str(tmp_path / "out"),
            "--teleop",
            "none",
            "--timeout",
            "3",
            "--domain-id",
            str(ros_domain),
        ],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1, f"{r.stdout}\n{r.stderr}"
    assert "episode 1 started" in r.stdout and "is sim_node in ros.mode realtime?" in r.stdout
    assert not (tmp_path / "out").exists()
