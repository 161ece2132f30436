"""The arena tele-operator (ppod_ros.envs.teleop), the cmd_vel mapping and the shipped demonstrations."""

from __future__ import annotations

import numpy as np
import pytest

from ppod_ros.envs.arena import TASKS, ArenaEnv, action_parts, task_name
from ppod_ros.envs.arena_tools import (
    ALL_TASK_NAMES,
    DATA_DIR,
    demo_path,
    main,
    make_arena_demos,
    record_teleop_episode,
    replay_states,
)
from ppod_ros.envs.teleop import ArenaTeleop, action_to_twist, plan_path, twist_to_action


# -- cmd_vel mapping -------------------------------------------------------------------------------
def test_twist_to_action_table():
    # REP 103: +linear.x forward, +angular.z counter-clockwise (left); index = 3 * move + turn
    cases = {(0, 0): 0, (0, -1): 1, (0, 1): 2, (1, 0): 3, (1, -1): 4, (1, 1): 5, (-1, 0): 6, (-1, -1): 7, (-1, 1): 8}
    for (lx, az), a in cases.items():
        assert twist_to_action(0.5 * lx, 0.8 * az) == a
    assert twist_to_action(0.04, -0.04) == 0  # inside the dead band
    assert twist_to_action(0.2, 0.0, deadband_linear=0.3) == 0
    assert twist_to_action(float("nan"), 1.0) == 0 and twist_to_action(1.0, float("inf")) == 0
    for a in range(9):
        lx, az = action_to_twist(a)
        assert twist_to_action(lx, az) == a
        move, turn = action_parts(a)
        assert (lx > 0, lx < 0) == (move == 1, move == 2) and (az > 0, az < 0) == (turn == 2, turn == 1)
    with pytest.raises(ValueError):
        action_to_twist(9)


def test_twist_speeds_are_the_robots():
    from ppod_ros.envs.arena import AgentParams
    from ppod_ros.envs.teleop import BACKWARD_SPEED, FORWARD_SPEED, TURN_RATE

    ag = AgentParams()
    assert (FORWARD_SPEED, BACKWARD_SPEED, TURN_RATE) == pytest.approx(
        (ag.forward_speed, ag.backward_speed, ag.turn_rate)
    )


def test_positive_angular_z_turns_left_in_the_env():
    env = ArenaEnv("one_box_easy", reduced=True, resolution=16)
    try:
        _, info = env.reset(seed=0, options=dict(agent=(15.0, 15.0, 0.0)))
        _, _, _, _, info = env.step(twist_to_action(0.0, 1.0))
        assert info["agent_yaw"] > 0.1  # counter-clockwise, as REP 103 says
        _, _, _, _, info = env.step(twist_to_action(1.0, 0.0))
        assert info["agent_pos"][0] > 15.0
    finally:
        env.close()


# -- planner ---------------------------------------------------------------------------------------
def test_plan_path_goes_round_obstacles():
    wall = (4.0, 6.0, 0.0, 8.0)
    path = plan_path((1.0, 2.0), (9.0, 2.0), [wall], (0.0, 10.0, 0.0, 10.0))
    assert path[-1] == (9.0, 2.0) and len(path) >= 3
    assert any(q[1] > 8.0 for q in path)  # over the top of the wall
    pts = [(1.0, 2.0)] + path
    for a, b in zip(pts, pts[1:]):
        for t in np.linspace(0, 1, 50):
            x, y = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
            assert not (wall[0] + 1e-6 < x < wall[1] - 1e-6 and wall[2] + 1e-6 < y < wall[3] - 1e-6)
    assert plan_path((1.0, 2.0), (9.0, 2.0), [(4.0, 6.0, -1.0, 11.0)], (0.0, 10.0, 0.0, 10.0)) is None


# -- the tele-operator solves the tasks ------------------------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_teleop_solves_each_reduced_task(task):
    env = ArenaEnv(task, reduced=True, resolution=16)
    try:
        for seed in (101, 202, 303):
            ep, states = record_teleop_episode(env, seed, keep_obs=False)
            assert ep.success and ep.meta["success"] and ep.ret == 1.0, (task, seed)
            assert ep.terminated[-1] and not ep.truncated.any()
            assert len(states) == len(ep) + 1 and states[-1]["success"]
    finally:
        env.close()


def test_teleop_solves_a_full_task():
    env = ArenaEnv("one_box_hard", resolution=16)
    try:
        for seed in (5, 6):
            ep, _ = record_teleop_episode(env, seed, keep_obs=False)
            assert ep.success, seed
    finally:
        env.close()


def test_act_and_twist_take_the_same_decisions():
    runs = []
    for via_twist in (False, True):
        env = ArenaEnv("two_boxes_hard", reduced=True, resolution=16)
        try:
            ep, _ = record_teleop_episode(env, 7, via_twist=via_twist, keep_obs=False)
        finally:
            env.close()
        runs.append(ep.actions[:, 0])
    assert np.array_equal(runs[0], runs[1])
    # and twist() is act() at the robot's speeds
    env = ArenaEnv("one_box_easy", reduced=True, resolution=16)
    try:
        _, info = env.reset(seed=3)
        a, b = ArenaTeleop.for_env(env), ArenaTeleop.for_env(env)
        for _ in range(40):
            act = a.act(info)
            lx, az = b.twist(info)
            assert twist_to_action(lx, az) == act
            assert (lx, az) == pytest.approx(
                action_to_twist(
                    act, env.arena.agent.forward_speed, env.arena.agent.backward_speed, env.arena.agent.turn_rate
                )
            )
            _, _, te, tr, info = env.step(act)
    finally:
        env.close()


# -- demonstrations --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALL_TASK_NAMES)
def test_shipped_demonstration(name):
    from ppod_ros.io.bags import read_episode

    path = DATA_DIR / name / "demo_000.mcap"
    assert path.exists(), f"{path} missing: run `ppod arena demos`"
    assert path.stat().st_size < 5e6
    ep = read_episode(path, expect_task=name)
    m = ep.meta
    assert m["task"] == name and m["source"] == "teleop" and m["success"] and m["length"] == len(ep)
    assert m["return"] == pytest.approx(1.0) and ep.ret == pytest.approx(1.0)
    res = 64 if name.endswith("_mini") else 84
    assert ep.obs.shape == (len(ep) + 1, res, res, 3) and ep.obs.dtype == np.uint8
    assert ep.actions.shape == (len(ep), 1) and ep.actions.dtype == np.float64
    assert np.all(ep.actions == np.round(ep.actions)) and ep.actions.min() >= 0 and ep.actions.max() <= 8
    assert np.all(ep.logps == 0) and np.all(np.isnan(ep.values))
    assert ep.terminated[-1] and not ep.terminated[:-1].any() and not ep.truncated.any()
    # the env is deterministic per seed: replaying the actions reproduces the success
    states = replay_states(name, ep.actions[:, 0], m["seed"], m.get("frame_skip", 2))
    assert len(states) == len(ep) + 1 and states[-1]["success"]


def test_first_observation_of_the_demo_is_the_reset_frame():
    from ppod_ros.io.bags import read_episode

    name = "one_box_easy_mini"
    ep = read_episode(DATA_DIR / name / "demo_000.mcap")
    env = ArenaEnv("one_box_easy", reduced=True)
    try:
        obs, _ = env.reset(seed=ep.meta["seed"])
        assert np.array_equal(obs, ep.obs[0])
        obs, *_ = env.step(int(ep.actions[0, 0]))
        assert np.array_equal(obs, ep.obs[1])
    finally:
        env.close()


def test_make_arena_demos_and_cli(tmp_path):
    from ppod_ros.io.bags import read_episode

    paths = make_arena_demos(tmp_path, tasks=["one_box_easy_mini"], seed=4, log=lambda *_: None)
    assert paths == [tmp_path / "one_box_easy_mini" / "demo_000.mcap"]
    ep = read_episode(paths[0])
    assert ep.meta["seed"] >= 4 and ep.meta["success"] and ep.meta["env_id"] == "ppod_ros/OneBoxEasyMini-v0"
    assert demo_path("one_box_easy_mini", tmp_path) == paths[0]
    # `ppod demos make TASK --out DIR` writes DIR/demo_000.mcap, a folder `demo_dir` can name
    from ppod_ros.tools.demos import main as demos_main

    assert demos_main(["make", "one_box_easy_mini", "--seed", "4", "--out", str(tmp_path / "mine")]) == 0
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["demo_000.mcap"]
    assert demos_main(["make", "one_box_easy_mini", "--out", str(tmp_path / "mine")]) == 2  # refused, kept
    # pictures from the CLI
    assert (
        main(["strip", "one_box_easy_mini", "--demo", str(paths[0]), "--frames", "4", "--out", str(tmp_path / "s.png")])
        == 0
    )
    assert main(["trajectory", "one_box_easy_mini", "--demo", str(paths[0]), "--out", str(tmp_path / "t.png")]) == 0
    assert main(["layout", "--out", str(tmp_path)]) == 0
    for f in ("s.png", "t.png", "arena_layout.png"):
        assert (tmp_path / f).stat().st_size > 1000
    assert main(["strip", "no_such_task"]) == 2
    assert task_name("two_boxes_hard", True) in ALL_TASK_NAMES
