"""Sparse LunarLander / Reacher: the reward rules fire exactly as documented; registration."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import ppod_ros.envs as envs
from ppod_ros.envs.scripted import reacher_ik_angles
from ppod_ros.envs.sparse import SparseLunarLander


# -- registration ---------------------------------------------------------------------------------
def test_all_ids_registered_and_idempotent():
    for env_id in envs.ENV_IDS:
        assert env_id in gym.registry
        assert env_id.split("/", 1)[1] in gym.registry  # the bare alias for "module:Id"
    assert envs.register_envs() == []  # second call registers nothing
    for task in envs.ARENA_TASKS:
        for reduced in (False, True):
            spec = gym.spec(envs.arena_env_id(task, reduced))
            assert spec.entry_point == "ppod_ros.envs.arena:make_arena"
            assert spec.kwargs == {"task": task, "reduced": reduced}
    assert envs.arena_env_id("one_box_easy") == "ppod_ros/OneBoxEasy-v0"
    assert envs.arena_env_id("two_boxes_hard", True) == "ppod_ros/TwoBoxesHardMini-v0"
    assert "ppod_ros/OneBoxEasyMini-v0" in envs.ENV_IDS


def test_module_colon_id_form_in_fresh_interpreter():
    code = (
        "import gymnasium as gym\n"
        "for i in ('ppod_ros.envs:SparseLunarLander-v0', 'ppod_ros.envs:ppod_ros/Corridor-v0'):\n"
        "    e = gym.make(i); o, _ = e.reset(seed=0); e.close()\n"
        "print('OK', o.dtype)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "OK" in out.stdout


# -- LunarLander ----------------------------------------------------------------------------------
def _lander_env(**kw) -> SparseLunarLander:
    return gym.make("ppod_ros/SparseLunarLander-v0", **kw).unwrapped


def _place_on_pad(env: SparseLunarLander, drop: float = 0.02) -> None:
    """Move lander + legs (rigidly) so the feet hang `drop` above the pad centre, at rest."""
    bodies = [env.lander, *env.legs]
    min_y = min((leg.transform * v)[1] for leg in env.legs for f in leg.fixtures for v in f.shape.vertices)
    dx = 0.5 * (env.helipad_x1 + env.helipad_x2) - env.lander.position[0]
    dy = env.helipad_y - min_y + drop
    for b in bodies:
        b.position = (b.position[0] + dx, b.position[1] + dy)
        b.linearVelocity = (0.0, 0.0)
        b.angularVelocity = 0.0


def test_lander_spaces():
    env = gym.make("ppod_ros/SparseLunarLander-v0")
    assert env.action_space == gym.spaces.Discrete(4)
    assert env.observation_space.shape == (8,)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    env.close()


def test_lander_rest_on_both_legs_gives_1_and_terminates():
    env = _lander_env()
    env.reset(seed=3)
    _place_on_pad(env)
    rewards = []
    for _ in range(300):
        obs, r, term, trunc, info = env.step(0)
        rewards.append(r)
        if term or trunc:
            break
    assert term and not trunc
    assert rewards[-1] == 1.0 and sum(rewards[:-1]) == 0.0
    assert info["is_success"] is True
    assert not env.lander.awake and obs[6] == 1.0 and obs[7] == 1.0
    assert info["base_reward"] == 100.0  # the base env's own rest condition


def test_lander_rest_without_legs_down_gives_0():
    env = _lander_env()
    env.reset(seed=0)
    for b in (env.lander, *env.legs):  # asleep in mid-air: rest, but no leg contact
        b.awake = False
    obs, r, term, trunc, info = env.step(0)
    assert (r, term, trunc, info["is_success"]) == (0.0, True, False, False)
    assert obs[6] == 0.0 and obs[7] == 0.0


def test_lander_crash_gives_0():
    env = _lander_env()
    env.reset(seed=0)
    for _ in range(300):  # no-op: free fall onto the body
        _, r, term, trunc, info = env.step(0)
        assert r == 0.0
        if term or trunc:
            break
    assert term and env.game_over and info["is_success"] is False


def test_lander_crash_while_at_rest_is_failure():
    env = _lander_env()
    env.reset(seed=3)
    _place_on_pad(env)
    for _ in range(300):
        # stop one step before rest would be declared: put everything to sleep and crash
        _, r, term, _, info = env.step(0)
        if not term and all(leg.ground_contact for leg in env.legs):
            break
    env.game_over = True
    for b in (env.lander, *env.legs):
        b.awake = False
    _, r, term, trunc, info = env.step(0)
    assert info["base_reward"] == 100.0  # the base env would reward this
    assert (r, term, info["is_success"]) == (0.0, True, False)


def test_lander_out_of_bounds_gives_0():
    env = _lander_env()
    env.reset(seed=0)
    for b in (env.lander, *env.legs):
        b.position = (b.position[0] + 12.0, b.position[1])
    obs, r, term, _, info = env.step(0)
    assert abs(obs[0]) >= 1.0
    assert (r, term, info["is_success"]) == (0.0, True, False)


def test_lander_truncates_at_300():
    env = _lander_env()
    env.reset(seed=0)
    for t in range(1, 301):
        for b in (env.lander, *env.legs):  # keep it hovering
            b.linearVelocity = (0.0, 0.0)
            b.angularVelocity = 0.0
        _, r, term, trunc, info = env.step(0)
        assert r == 0.0 and not term
        assert trunc == (t == 300)
    assert info["is_success"] is False
    env.reset(seed=1)  # the counter restarts
    _, _, _, trunc, _ = env.step(0)
    assert not trunc


def test_lander_deterministic_per_seed():
    def run(seed):
        env = gym.make("ppod_ros/SparseLunarLander-v0")
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(60):
            obs, *_ = env.step(int(rng.integers(4)))
            out.append(obs)
        env.close()
        return np.stack(out)

    assert np.array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


# -- Reacher --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reacher():
    env = gym.make("ppod_ros/SparseReacher-v0")
    yield env
    env.close()


def test_reacher_spaces(reacher):
    assert reacher.action_space.shape == (2,)
    assert np.all(reacher.action_space.low == -1) and np.all(reacher.action_space.high == 1)
    assert reacher.observation_space.shape == (10,)
    obs, _ = reacher.reset(seed=0)
    assert obs.dtype == np.float32 and reacher.observation_space.contains(obs)
    u = reacher.unwrapped
    assert 0.03 <= np.linalg.norm(u.target()[:2]) <= 0.2
    np.testing.assert_allclose(obs[0:2], u.target()[:2], atol=1e-6)
    np.testing.assert_allclose(obs[2:4], (u.fingertip() - u.target())[:2], atol=1e-6)


@pytest.mark.parametrize("d", [0.0, 0.005, 0.0099, 0.01, 0.0101, 0.02, 0.05])
def test_reacher_reward_at_known_distances(reacher, d):
    u = reacher.unwrapped
    reacher.reset(seed=1)
    target = np.array([0.08, 0.11])
    angle = 0.7
    tip = target + d * np.array([math.cos(angle), math.sin(angle)])
    theta, gamma = reacher_ik_angles(tip[0], tip[1], 0.0, 1.0)
    u.set_state(theta, gamma, target)
    assert u.distance() == pytest.approx(d, abs=1e-6)
    _, r, term, trunc, info = reacher.step(np.zeros(2))  # zero torque, zero velocity: no motion
    assert info["distance"] == pytest.approx(d, abs=1e-6)
    assert not term and not trunc
    if d < 0.01 - 1e-6:
        assert r == pytest.approx(1.0 - d / 0.01, abs=1e-4) and r > 0
    elif d > 0.01 + 1e-6:
        assert r == 0.0
    else:  # at the boundary
        assert 0.0 <= r <= 1e-4
    assert r == u.reward_for_distance(info["distance"])


def test_reacher_truncates_at_150_without_termination(reacher):
    u = reacher.unwrapped
    reacher.reset(seed=2)
    theta, gamma = reacher_ik_angles(*u.target()[:2], 0.0, 1.0)
    u.set_state(theta, gamma)  # on the target: reward every step, still no termination
    total = 0.0
    for t in range(1, 151):
        _, r, term, trunc, info = reacher.step(np.zeros(2))
        total += r
        assert not term
        assert trunc == (t == 150)
    assert total > 100 and info["is_success"] is True


def test_reacher_unsuccessful_episode(reacher):
    reacher.reset(seed=3)
    u = reacher.unwrapped
    tip = -u.target()[:2] / np.linalg.norm(u.target()[:2]) * 0.15  # opposite side
    u.set_state(*reacher_ik_angles(tip[0], tip[1], 0.0, 1.0))
    for _ in range(150):
        _, r, term, trunc, info = reacher.step(np.zeros(2))
        assert r == 0.0
    assert trunc and info["is_success"] is False


def test_reacher_deterministic_per_seed():
    def run(seed):
        env = gym.make("ppod_ros/SparseReacher-v0")
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(50):
            obs, *_ = env.step(rng.uniform(-1, 1, size=2))
            out.append(obs)
        env.close()
        return np.stack(out)

    a = run(7)
    assert np.array_equal(a, run(7))
    assert not np.array_equal(a, run(8))


def test_reacher_torque_moves_arm(reacher):
    reacher.reset(seed=0)
    u = reacher.unwrapped
    u.set_state(0.0, 0.0)
    for _ in range(5):
        reacher.step(np.array([1.0, 0.0]))
    theta, theta_dot = u._joint_state("joint0")
    assert theta > 0.05 and theta_dot > 0


def test_lander_pickles_with_its_own_kwargs():
    import pickle

    env = SparseLunarLander(max_steps=123)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.max_steps == 123 and clone.continuous is False
