"""Corridor and MemoryCue."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest

import ppod_ros.envs  # noqa: F401
from ppod_ros.envs.scripted import corridor_solver, memory_cue_solver
from ppod_ros.envs.toy import Corridor, MemoryCue, corridor_random_success_probability


# -- Corridor -------------------------------------------------------------------------------------
def test_corridor_spaces_and_obs():
    env = gym.make("ppod_ros/Corridor-v0")
    u = env.unwrapped
    assert (u.length, u.n_actions, u.n_start, u.max_steps) == (12, 4, 3, 36)
    assert env.action_space == gym.spaces.Discrete(4)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (12,) and env.observation_space.contains(obs)
    assert obs.sum() == 1.0 and obs[info["cell"]] == 1.0
    env.close()
    noisy = Corridor(noise_dims=3)
    obs, _ = noisy.reset(seed=0)
    assert obs.shape == (15,) and noisy.observation_space.contains(obs)
    assert np.any(obs[12:] != 0)


def test_corridor_layout_fixed_across_episodes_and_seeds():
    a, b = Corridor(), Corridor()
    a.reset(seed=1)
    b.reset(seed=2)
    assert np.array_equal(a.layout, b.layout)
    assert not np.array_equal(Corridor(layout_seed=0).layout, Corridor(layout_seed=1).layout)
    starts = {Corridor().reset(seed=s)[1]["cell"] for s in range(50)}
    assert starts == {0, 1, 2}


def test_corridor_dynamics():
    env = Corridor()
    env.reset(seed=0, options={"start": 2})
    wrong = (env.correct_action() + 1) % env.n_actions
    obs, r, term, trunc, info = env.step(wrong)
    assert info["cell"] == 0 and obs[0] == 1.0 and r == 0.0 and not term
    obs, r, _, _, info = env.step(env.correct_action())
    assert info["cell"] == 1 and r == 0.0
    # time limit 3L, no success
    env.reset(seed=0, options={"start": 0})
    for t in range(1, 37):
        _, r, term, trunc, info = env.step((env.correct_action() + 1) % 4)
        assert r == 0.0 and not term and trunc == (t == 36)
    assert info["is_success"] is False


@pytest.mark.parametrize("start", range(12))
def test_corridor_solver_succeeds_from_every_start(start):
    env = gym.make("ppod_ros/Corridor-v0")
    obs, _ = env.reset(seed=start, options={"start": start})
    ret, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(corridor_solver(env, obs))
        ret += r
        steps += 1
        if term or trunc:
            break
    assert term and not trunc and ret == 1.0 and info["is_success"] is True
    assert steps == 12 - start
    env.close()


def test_corridor_random_policy_probability_exact_small_case():
    # brute force over all action sequences: L=3, K=2, T=5, starts {0, 1}
    L, K, T, n = 3, 2, 5, 2
    layout = Corridor(length=L, n_actions=K, n_start=n, max_steps=T).layout
    total = 0.0
    for s in range(n):
        for seq in itertools.product(range(K), repeat=T):
            c = s
            for a in seq:
                c = c + 1 if a == layout[c] else 0
                if c == L:
                    total += 1.0 / (n * K**T)
                    break
    assert corridor_random_success_probability(L, K, T, n) == pytest.approx(total, rel=1e-12)


def test_corridor_random_policy_essentially_never_succeeds():
    env = Corridor()
    p = env.random_success_probability()
    assert p < 1e-5  # 1.49e-6 for the defaults (see the docstring)
    rng = np.random.default_rng(0)
    successes, frames = 0, 0
    for ep in range(2000):
        env.reset(seed=ep)
        while True:
            _, r, term, trunc, _ = env.step(int(rng.integers(4)))
            frames += 1
            if term or trunc:
                successes += int(r > 0)
                break
    assert successes == 0
    assert frames > 2000 * 30  # most episodes run to the limit


# -- MemoryCue ------------------------------------------------------------------------------------
def _rollout(env, cue, actions):
    obs, _ = env.reset(seed=0, options={"cue": cue})
    frames, rewards, terms = [obs], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        frames.append(obs)
        rewards.append(r)
        terms.append(term)
        assert not trunc
        if term:
            break
    return frames, rewards, terms, info


@pytest.mark.parametrize("mode", ["image", "vector"])
def test_memory_cue_visible_only_at_t0(mode):
    env_id = "ppod_ros/MemoryCue-v0" if mode == "image" else "ppod_ros/MemoryCueVector-v0"
    env = gym.make(env_id)
    u = env.unwrapped
    f0, *_ = _rollout(env, 0, [0] * 20)
    f1, *_ = _rollout(env, 1, [0] * 20)
    assert len(f0) == len(f1) == u.delay + 3  # s_0 .. s_{delay+1} + terminal obs
    assert not np.array_equal(f0[0], f1[0])  # the cue differs
    assert np.any(f0[0] != 0) and np.any(f1[0] != 0)
    for t in range(1, len(f0)):  # everything after t=0 is identical for both cues
        assert np.array_equal(f0[t], f1[t])
        assert env.observation_space.contains(f0[t])
    for t in range(1, u.delay + 1):
        assert not np.any(f0[t])  # blank
    assert np.any(f0[u.query_step])  # the query frame is not blank
    if mode == "image":
        assert f0[0].shape == (36, 36, 3) and f0[0].dtype == np.uint8
    else:
        assert f0[0].shape == (3,) and f0[0].dtype == np.float32
    env.close()


@pytest.mark.parametrize("cue", [0, 1])
@pytest.mark.parametrize("answer", [0, 1])
def test_memory_cue_reward_iff_action_matches(cue, answer):
    env = MemoryCue()
    # actions before the query are ignored: use the wrong one there
    actions = [1 - answer] * (env.delay + 1) + [answer]
    _, rewards, terms, info = _rollout(env, cue, actions)
    assert len(rewards) == env.delay + 2
    assert terms == [False] * (env.delay + 1) + [True]
    assert sum(rewards[:-1]) == 0.0
    assert rewards[-1] == float(answer == cue) and info["is_success"] == (answer == cue)


def test_memory_cue_memoryless_policy_gets_half_and_solver_all():
    env = gym.make("ppod_ros/MemoryCueVector-v0")
    fixed, solved = 0, 0
    for ep in range(400):
        obs, _ = env.reset(seed=ep)
        while True:
            obs, r, term, _, _ = env.step(0)
            if term:
                fixed += int(r)
                break
        obs, _ = env.reset(seed=ep)
        while True:
            obs, r, term, _, _ = env.step(memory_cue_solver(env, obs))
            if term:
                solved += int(r)
                break
    assert 0.4 < fixed / 400 < 0.6
    assert solved == 400
    env.close()


def test_memory_cue_deterministic_per_seed():
    a, b = MemoryCue(), MemoryCue()
    seq_a = [(a.reset(seed=s), a.cue)[1] for s in range(30)]
    seq_b = [(b.reset(seed=s), b.cue)[1] for s in range(30)]
    assert seq_a == seq_b and set(seq_a) == {0, 1}


def test_memory_cue_image_fits_nature_cnn():
    torch = pytest.importorskip("torch")
    cnn = torch.nn.Sequential(
        torch.nn.Conv2d(12, 32, 8, stride=4),
        torch.nn.ReLU(),
        torch.nn.Conv2d(32, 64, 4, stride=2),
        torch.nn.ReLU(),
        torch.nn.Conv2d(64, 64, 3, stride=1),
        torch.nn.ReLU(),
    )
    obs, _ = MemoryCue().reset(seed=0)
    x = torch.zeros(1, 12, *obs.shape[:2])  # 4 stacked frames
    assert cnn(x).shape == (1, 64, 1, 1)
    with pytest.raises(RuntimeError):
        cnn(torch.zeros(1, 12, 35, 35))
