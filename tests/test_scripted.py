"""Scripted controllers produce successful, well-formed Episodes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ppod_ros.envs  # noqa: F401
from ppod_ros.core.episode import Episode
from ppod_ros.envs.scripted import (
    CONTROLLERS,
    corridor_solver,
    lunar_lander_heuristic,
    make_demos,
    memory_cue_solver,
    reacher_ik,
    record_episode,
)

CASES = [
    # env id, controller, seed, obs shape, obs dtype, act_dim
    ("ppod_ros/SparseLunarLander-v0", lunar_lander_heuristic, 1, (8,), np.float32, 1),
    ("ppod_ros/SparseReacher-v0", reacher_ik, 0, (10,), np.float32, 2),
    ("ppod_ros/Corridor-v0", corridor_solver, 0, (12,), np.float32, 1),
    ("ppod_ros/MemoryCue-v0", memory_cue_solver, 0, (36, 36, 3), np.uint8, 1),
    ("ppod_ros/MemoryCueVector-v0", memory_cue_solver, 0, (3,), np.float32, 1),
]


def check_episode(ep: Episode, obs_shape, obs_dtype, act_dim):
    T = len(ep)
    assert T >= 1
    assert ep.obs.shape == (T + 1, *obs_shape) and ep.obs.dtype == obs_dtype
    assert ep.actions.shape == (T, act_dim) and ep.actions.dtype == np.float64
    assert ep.rewards.shape == (T,) and ep.rewards.dtype == np.float64
    for flags in (ep.terminated, ep.truncated):
        assert flags.shape == (T,) and flags.dtype == bool
        assert not flags[:-1].any()
    assert ep.terminated[-1] or ep.truncated[-1]
    assert ep.logps.shape == (T,) and ep.logps.dtype == np.float64 and np.all(ep.logps == 0)
    assert ep.values.shape == (T + 1,) and np.all(np.isnan(ep.values))
    m = ep.meta
    assert set(m) >= {"task", "seed", "success", "return", "length", "source"}
    assert m["source"] == "scripted" and m["length"] == T
    assert m["return"] == pytest.approx(ep.ret)
    assert isinstance(m["success"], bool) and isinstance(m["seed"], int)


@pytest.mark.parametrize("env_id,controller,seed,shape,dtype,act_dim", CASES, ids=[c[0] for c in CASES])
def test_record_episode_success_and_format(env_id, controller, seed, shape, dtype, act_dim):
    env = gym.make(env_id)
    ep = record_episode(env, controller, seed, env_id)
    env.close()
    check_episode(ep, shape, dtype, act_dim)
    assert ep.success and ep.ret > 0
    assert ep.meta["task"] == env_id and ep.meta["seed"] == seed
    assert CONTROLLERS[env_id] is controller


def test_recorded_episode_replays_exactly():
    """Re-executing the recorded actions from the same seed reproduces obs and rewards."""
    for env_id, controller, seed, *_ in CASES[:3]:
        env = gym.make(env_id)
        ep = record_episode(env, controller, seed, env_id)
        obs, _ = env.reset(seed=seed)
        assert np.array_equal(obs, ep.obs[0])
        space = env.action_space
        for t in range(len(ep)):
            a = int(ep.actions[t, 0]) if isinstance(space, gym.spaces.Discrete) else ep.actions[t].astype(np.float32)
            obs, r, term, trunc, _ = env.step(a)
            assert np.array_equal(obs, ep.obs[t + 1]) and r == ep.rewards[t]
            assert (term, trunc) == (ep.terminated[t], ep.truncated[t])
        env.close()


def test_discrete_action_is_index_as_float():
    env = gym.make("ppod_ros/Corridor-v0")
    ep = record_episode(env, corridor_solver, 3, "c")
    layout = env.unwrapped.layout
    cells = ep.obs[:-1].argmax(axis=1)
    np.testing.assert_array_equal(ep.actions[:, 0], layout[cells].astype(np.float64))


def test_lunar_lander_heuristic_is_gymnasiums():
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = gym.make("ppod_ros/SparseLunarLander-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        a = lunar_lander_heuristic(env, obs)
        assert a == heuristic(env.unwrapped, obs)
        obs, *_ = env.step(a)
    env.close()


def test_make_demos_successes_only():
    # seed 8 is one of the heuristic's failures (still airborne at the 300-step limit)
    env = gym.make("ppod_ros/SparseLunarLander-v0")
    assert not record_episode(env, lunar_lander_heuristic, 8, "x").success
    env.close()
    demos = make_demos("ppod_ros/SparseLunarLander-v0", lunar_lander_heuristic, n=2, seed0=8)
    assert [d.meta["seed"] for d in demos] == [9, 10]
    assert all(d.success and d.rewards[-1] == 1.0 and d.terminated[-1] for d in demos)
    for d in demos:
        check_episode(d, (8,), np.float32, 1)


def test_make_demos_default_controller_and_module_form():
    demos = make_demos("ppod_ros.envs:Corridor-v0", n=3, seed0=0)
    assert len(demos) == 3 and all(d.success for d in demos)
    assert demos[0].meta["task"] == "ppod_ros.envs:Corridor-v0"
    full = make_demos("ppod_ros/Corridor-v0", n=1, seed0=0, reset_options={"start": 0})[0]
    assert full.obs[0][0] == 1.0 and len(full) == 12  # covers every start cell
    reach = make_demos("ppod_ros/SparseReacher-v0", n=1, seed0=4)
    assert reach[0].success and reach[0].meta["seed"] == 4 and len(reach[0]) == 150


def test_make_demos_raises_when_impossible():
    def wrong(env, obs):
        return (env.unwrapped.correct_action() + 1) % 4

    with pytest.raises(RuntimeError, match="only 0 of 1"):
        make_demos("ppod_ros/Corridor-v0", wrong, n=1, max_tries=3)


def test_the_human_like_demonstrator_acts_late_and_lapses():
    from ppod_ros.envs.scripted import HumanLike

    calls = []

    def controller(env, obs):
        calls.append(float(obs[0]))
        return int(obs[0]) % 4

    late = HumanLike(controller, delay=2, lapse=0.0)
    assert [late(None, np.array([t])) for t in range(5)] == [0, 0, 0, 1, 2]  # it sees t - 2 (t = 0 at first)
    late.reset()
    assert late(None, np.array([7.0])) == 3 and calls[-1] == 7.0  # a new episode forgets the old one
    always = HumanLike(controller, delay=0, lapse=1.0, lapse_steps=3, seed=1)
    n = len(calls)
    out = [always(None, np.array([t])) for t in range(6)]
    assert len(calls) == n and set(out) <= {0}  # lapses all the time: never asks the controller
    with pytest.raises(ValueError, match="delay >= 0"):
        HumanLike(controller, delay=-1)


def test_human_like_lunar_lander_demos_are_successes_and_reproducible(tmp_path):
    from ppod_ros.io.bags import read_episode
    from ppod_ros.tools.demos import main, make_scripted_demos

    a = make_scripted_demos("sparse_lunar_lander", 2, tmp_path / "a", log=lambda s: None, demonstrator="human")
    b = make_scripted_demos("sparse_lunar_lander", 2, tmp_path / "b", log=lambda s: None, demonstrator="human")
    for pa, pb in zip(a, b):
        ea, eb = read_episode(pa, expect_task="sparse_lunar_lander"), read_episode(pb)
        assert ea.success and ea.meta["source"] == "human_like"
        np.testing.assert_array_equal(ea.actions, eb.actions)
    scripted = make_scripted_demos("sparse_lunar_lander", 2, tmp_path / "c", log=lambda s: None)
    assert not np.array_equal(read_episode(scripted[0]).actions, read_episode(a[0]).actions)
    assert main(["make", "corridor", "--demonstrator", "human", "--out", str(tmp_path / "d")]) == 2


def test_demos_make_refuses_a_folder_holding_bags_before_running_and_force_replaces_them(tmp_path, capsys, monkeypatch):
    from ppod_ros.tools.demos import main

    out = tmp_path / "corridor"
    assert main(["make", "corridor", "--out", str(out)]) == 0
    bag = out / "demo_000.mcap"
    before = bag.read_bytes()
    (out / "demo_007.mcap").write_bytes(before)  # a bag an earlier, larger set left
    capsys.readouterr()
    assert main(["make", "corridor", "--out", str(out), "--seed", "3"]) == 2
    err = capsys.readouterr().err
    assert "holds 2 episode bag(s) already" in err and "--force" in err and "Traceback" not in err
    assert bag.read_bytes() == before and (out / "demo_007.mcap").exists()  # nothing touched
    # a forced remake that fails leaves the old bags as they were (the new set is swapped in whole)
    from ppod_ros.envs import scripted

    def gives_up(*_args, **_kw):
        raise RuntimeError("the controller gave up")

    with monkeypatch.context() as mp:
        mp.setattr(scripted, "make_demos", gives_up)
        capsys.readouterr()
        assert main(["make", "corridor", "--out", str(out), "--force"]) == 1
        assert "the controller gave up" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["demo_000.mcap", "demo_007.mcap"]
    assert bag.read_bytes() == before and not list(tmp_path.glob(".corridor.new-*"))  # nothing left behind
    assert main(["make", "corridor", "--out", str(out), "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["demo_000.mcap"]  # the stale bag is not trained on
    assert main(["check", str(out), "--task", "corridor"]) == 0
    (tmp_path / "file").write_text("x")
    assert main(["make", "corridor", "--out", str(tmp_path / "file")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["make", "corridor", "--n", "0", "--out", str(tmp_path / "none")]) == 2


def test_demos_check_counts_bag_folders_and_fails_on_a_folder_without_bags(tmp_path, capsys):
    from ppod_ros.io.bags import write_episode
    from ppod_ros.tools.demos import main, make_scripted_demos

    (tmp_path / "empty").mkdir()
    assert main(["check", str(tmp_path / "empty")]) == 1
    assert "no episode bags in" in capsys.readouterr().err
    [bag] = make_scripted_demos("corridor", 1, tmp_path / "d", log=lambda s: None)
    from ppod_ros.io.bags import read_episode

    write_episode(tmp_path / "d" / "as_folder", read_episode(bag))  # a bag folder, as training loads too
    capsys.readouterr()
    assert main(["check", str(tmp_path / "d")]) == 0
    assert "2 valid, 0 invalid" in capsys.readouterr().out


def test_demos_make_of_an_arena_refuses_options_that_do_not_apply(tmp_path, capsys):
    from ppod_ros.tools.demos import main

    assert main(["make", "one_box_easy_mini", "--n", "3", "--out", str(tmp_path)]) == 2
    assert main(["make", "one_box_easy_mini", "--demonstrator", "human", "--out", str(tmp_path)]) == 2
    assert "do not apply" in capsys.readouterr().err and not any(tmp_path.iterdir())
    assert main(["make", "no_such_task"]) == 2
