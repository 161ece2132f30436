"""The learner core: source-blindness, replayed steps, frame stacks and GRU resets, rollout holds."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

import ppod_ros.envs  # noqa: F401
from ppod_ros.algo.learner import Learner
from ppod_ros.algo.sources import LiveSlot, ReplaySlot
from ppod_ros.core.config import load_config
from ppod_ros.core.episode import EpisodeRecorder
from ppod_ros.core.protocol import ActionMsg, StepMsg
from ppod_ros.core.registry import algorithm


def corridor_cfg(**over):
    o = [f"{k}={v}" for k, v in over.items()]
    return load_config(
        None, ["env_id=ppod_ros/Corridor-v0", "ppo.num_steps=64", "ppo.num_minibatches=2", "ppo.epochs=1", *o]
    )


def make_learner(cfg, env, num_slots, logger=None):
    """The learner for ``cfg`` on ``env``'s spaces (what ``build(cfg).learner(n)`` makes, without
    re-seeding the RNGs or building an env from the config)."""
    return Learner(
        env.observation_space,
        env.action_space,
        num_slots,
        model=cfg.model,
        ppo=cfg.ppo,
        total_frames=cfg.total_frames,
        bc_on_replays=algorithm(cfg.algo).bc_on_replays,
        logger=logger,
    )


def run_episode(learner, slot_src, slot=0, recorder=None):
    """Drive one whole episode of ``slot_src`` through the learner; returns the StepMsgs."""
    msg = slot_src.start()
    seen = [msg]
    while True:
        if recorder is not None:
            recorder.on_step(msg)
        out = learner.act({slot: msg})
        a = out[slot]
        if recorder is not None:
            ep = recorder.on_action(a)
            if ep is not None:
                return seen, ep
        if slot_src.done:
            return seen, None
        msg = slot_src.step(a)
        seen.append(msg)


def test_messages_carry_no_source_field():
    names = {f.name for f in dataclasses.fields(StepMsg)} | {f.name for f in dataclasses.fields(ActionMsg)}
    assert not {"source", "is_demo", "replayed", "buffer"} & names


def test_replayed_episode_gives_identical_learner_inputs_except_logp():
    torch.manual_seed(0)
    cfg = corridor_cfg(num_envs=1)
    env = gym.make("ppod_ros/Corridor-v0", max_steps=20)
    learner = make_learner(cfg, env, 1)
    live_msgs, ep = run_episode(learner, LiveSlot(env, seed=3), recorder=EpisodeRecorder())
    assert ep is not None and len(ep) == len(live_msgs) - 1
    n_live = int(learner.storage.ptr[0])

    torch.manual_seed(0)
    learner2 = make_learner(cfg, env, 1)
    replay_msgs, _ = run_episode(learner2, ReplaySlot(ep))
    assert len(replay_msgs) == len(live_msgs)
    for a, b in zip(live_msgs, replay_msgs):
        assert a.t == b.t
        np.testing.assert_array_equal(a.obs, b.obs)
        assert (a.reward, a.terminated, a.truncated) == (b.reward, b.terminated, b.truncated)
        if a.t > 0:
            np.testing.assert_array_equal(a.action, b.action)
            assert b.logp == 0.0
            assert a.logp < 0.0  # a stochastic live policy never has probability exactly 1
    # ... and the learner stored the same transitions, differing only in the behaviour log-prob.
    s1, s2 = learner.storage, learner2.storage
    assert int(s2.ptr[0]) == n_live
    for field in ("obs", "starts", "actions", "rewards", "terminated", "truncated", "values"):
        np.testing.assert_array_equal(getattr(s1, field)[:n_live, 0], getattr(s2, field)[:n_live, 0], err_msg=field)
    assert np.all(s2.logps[:n_live, 0] == 0.0)
    assert np.all(s1.logps[:n_live, 0] < 0.0)


def test_learner_stores_executed_action_not_its_own_choice():
    cfg = corridor_cfg(num_envs=1)
    env = gym.make("ppod_ros/Corridor-v0")
    learner = make_learner(cfg, env, 1)
    obs = np.eye(env.observation_space.shape[0], dtype=np.float32)[0]
    learner.act({0: StepMsg(episode=5, t=0, obs=obs)})
    # the source executed action 3 regardless of what the learner chose
    learner.act({0: StepMsg(episode=5, t=1, obs=obs, reward=0.5, action=np.array([3.0]), logp=0.0)})
    assert learner.storage.actions[0, 0, 0] == 3.0
    assert learner.storage.logps[0, 0] == 0.0
    assert learner.storage.rewards[0, 0] == 0.5


def test_a_live_action_is_never_published_with_the_replay_mark():
    """logp 0 marks a replayed step; a policy certain of its action (a float32 log-prob of 0) still
    publishes a negative one, so its live steps are not taken for replayed ones."""
    cfg = corridor_cfg(num_envs=1)
    env = gym.make("ppod_ros/Corridor-v0")
    learner = make_learner(cfg, env, 1)
    with torch.no_grad():
        head = learner.model.policy_head
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.0] + [40.0] + [0.0] * (head.bias.numel() - 2)))  # a gap of 40
    obs = np.eye(env.observation_space.shape[0], dtype=np.float32)[0]
    a = learner.act({0: StepMsg(episode=5, t=0, obs=obs)})[0]
    assert a.action[0] == 1.0 and a.logp < 0.0 and a.logp == pytest.approx(0.0, abs=1e-29)
    learner.act({0: StepMsg(episode=5, t=1, obs=obs, action=a.action, logp=a.logp)})
    assert learner.storage.logps[0, 0] < 0.0  # stored as the live step it is


def test_a_continuous_actions_positive_log_density_is_published_as_it_is():
    from gymnasium.spaces import Box

    cfg = corridor_cfg(num_envs=1)
    obs_space = Box(-1.0, 1.0, (3,), np.float32)
    learner = Learner(obs_space, Box(-1.0, 1.0, (2,)), 1, model=cfg.model, ppo=cfg.ppo, total_frames=1000)
    with torch.no_grad():
        learner.model.log_std.fill_(-3.0)  # sigma 0.05: densities far above 1
    a = learner.act({0: StepMsg(episode=5, t=0, obs=np.zeros(3, np.float32))})[0]
    assert a.logp > 1.0  # not clamped: its ratio would be wrong


def test_step_that_does_not_follow_is_dropped():
    cfg = corridor_cfg(num_envs=1)
    env = gym.make("ppod_ros/Corridor-v0")
    logged = []
    learner = make_learner(cfg, env, 1, logger=logged.append)
    obs = np.zeros(env.observation_space.shape, np.float32)
    assert 0 in learner.act({0: StepMsg(episode=5, t=0, obs=obs)})
    assert learner.act({0: StepMsg(episode=5, t=3, obs=obs, action=np.array([0.0]))}) == {}
    assert learner.act({0: StepMsg(episode=6, t=1, obs=obs, action=np.array([0.0]))}) == {}
    assert learner.rejected["step"] == 2 and len(logged) == 1  # logged once, counted after
    assert 0 in learner.act({0: StepMsg(episode=5, t=1, obs=obs, action=np.array([0.0]))})


def test_gru_state_and_frame_stack_restart_at_every_episode_start():
    cfg = load_config(
        None,
        [
            "env_id=ppod_ros/MemoryCue-v0",
            "model.kind=cnn_gru",
            "model.gru_hidden=16",
            "model.frame_stack=2",
            "ppo.num_steps=50",
            "ppo.num_minibatches=1",
        ],
    )
    env = gym.make("ppod_ros/MemoryCue-v0")
    torch.manual_seed(1)
    learner = make_learner(cfg, env, 1)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, env.observation_space.shape, dtype=np.uint8) for _ in range(4)]
    learner.act({0: StepMsg(episode=1, t=0, obs=frames[0])})
    learner.act({0: StepMsg(episode=1, t=1, obs=frames[1], action=np.array([0.0]))})
    learner.act({0: StepMsg(episode=1, t=2, obs=frames[2], action=np.array([0.0]))})
    assert learner.hidden.abs().sum() > 0  # the GRU carries state inside an episode
    # A new episode (t = 0) of the same slot: same answer as a fresh learner with the same weights.
    a1 = learner.act({0: StepMsg(episode=2, t=0, obs=frames[3])})[0]
    fresh = make_learner(cfg, env, 1)
    fresh.model.load_state_dict(learner.model.state_dict())
    a2 = fresh.act({0: StepMsg(episode=9, t=0, obs=frames[3])})[0]
    assert a1.value == pytest.approx(a2.value, abs=1e-6)
    np.testing.assert_array_equal(learner.stackers[0].get(), np.concatenate([frames[3], frames[3]], axis=-1))
    assert learner.pending[0].start


def test_full_slots_are_held_until_every_slot_is_full():
    cfg = corridor_cfg(num_envs=2, **{"ppo.num_steps": 3})
    env = gym.make("ppod_ros/Corridor-v0")
    learner = make_learner(cfg, env, 2)
    obs = np.zeros(env.observation_space.shape, np.float32)
    a = np.array([0.0])
    learner.act({0: StepMsg(1, 0, obs), 1: StepMsg(2, 0, obs)})
    for t in (1, 2, 3):
        out = learner.act({0: StepMsg(1, t, obs, action=a)})
    assert out == {} and 0 in learner.held and learner.updates == 0  # slot 0 full, slot 1 not yet
    learner.act({1: StepMsg(2, 1, obs, action=a)})
    learner.act({1: StepMsg(2, 2, obs, action=a)})
    out = learner.act({1: StepMsg(2, 3, obs, action=a)})
    assert learner.updates == 1 and set(out) == {0, 1}  # the update ran and both slots were answered
    assert out[0].key == (1, 3) and out[1].key == (2, 3)
    assert learner.frames == 6


def test_abandoned_episode_is_cut_as_truncation():
    cfg = corridor_cfg(num_envs=1)
    env = gym.make("ppod_ros/Corridor-v0")
    learner = make_learner(cfg, env, 1)
    obs = np.zeros(env.observation_space.shape, np.float32)
    learner.act({0: StepMsg(1, 0, obs)})
    learner.act({0: StepMsg(1, 1, obs, action=np.array([0.0]))})
    v = learner.pending[0].value
    learner.act({0: StepMsg(2, 0, obs)})  # the source died; a new episode starts on the slot
    assert learner.storage.truncated[0, 0] and learner.storage.final_values[0, 0] == pytest.approx(v)


def test_a_restarted_learner_joins_running_episodes_instead_of_stalling_them():
    """After a restart (or on joining a running stack) the first step of a slot may be mid-episode:
    the learner answers it as an episode start (frame stack refilled, GRU reset) instead of waiting
    for a t = 0 that comes only after the slot timeout. A mid-episode step that does not follow the
    slot's own pending step is still refused."""
    cfg = corridor_cfg()
    env = gym.make(cfg.env_id)
    learner = make_learner(cfg, env, 1, logger=lambda text: None)
    obs = np.asarray(env.reset(seed=0)[0])
    mid = StepMsg(episode=9, t=5, obs=obs, reward=0.0, action=np.array([1.0]), logp=-0.3)
    out = learner.act({0: mid})
    assert 0 in out and out[0].key == (9, 5) and learner.adopted == 1
    nxt = StepMsg(episode=9, t=6, obs=obs, reward=0.0, action=out[0].action, logp=out[0].logp)
    assert 0 in learner.act({0: nxt})  # the episode goes on from there
    assert learner.storage.starts[0, 0] == 1.0  # the stored transition begins a sequence (GRU reset)
    jump = StepMsg(episode=9, t=9, obs=obs, reward=0.0, action=np.array([1.0]), logp=-0.3)
    assert learner.act({0: jump}) == {} and learner.rejected["step"] == 1
    learner.drop_in_flight()  # a restart: the next step joins again
    assert 0 in learner.act({0: jump}) and learner.adopted == 2


def test_frame_stack_of_images_is_the_concatenation_of_the_frames():
    from ppod_ros.algo.learner import FrameStacker

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (6, 5, 3), dtype=np.uint8) for _ in range(6)]
    st = FrameStacker(4)
    got = [st.reset(frames[0])] + [st.push(f) for f in frames[1:]]
    for t, g in enumerate(got):
        window = [frames[max(0, t - 3 + j)] for j in range(4)]  # the first frame repeats at a start
        assert g.dtype == np.uint8 and np.array_equal(g, np.concatenate(window, axis=-1))
    vec = FrameStacker(2)
    vec.reset(np.arange(3.0))
    assert np.array_equal(vec.push(np.arange(3.0) + 10), [0, 1, 2, 10, 11, 12])


def test_the_update_runs_with_its_own_torch_thread_count_and_acting_keeps_its_own():
    cfg = corridor_cfg(**{"ppo.num_steps": 4})
    env = gym.make(cfg.env_id)
    learner = make_learner(cfg, env, 1)
    learner.update_threads = 2
    seen = []
    real_update = learner.ppo.update
    learner.ppo.update = lambda storage: seen.append(torch.get_num_threads()) or real_update(storage)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        slot = LiveSlot(env, seed=0)
        msg = slot.start()
        while learner.updates == 0:
            out = learner.act({0: msg})
            msg = slot.start() if slot.done else slot.step(out[0])
        assert seen == [2] and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_lost_slot_does_not_hold_the_update_forever():
    """update_without: the held slots are updated on and answered; the quiet slot's partial rows
    are dropped (not counted as frames) and its next step starts a new share."""
    cfg = corridor_cfg(num_envs=3, **{"ppo.num_steps": 3})
    env = gym.make("ppod_ros/Corridor-v0")
    learner = make_learner(cfg, env, 3)
    obs = np.zeros(env.observation_space.shape, np.float32)
    a = np.array([0.0])
    learner.act({0: StepMsg(1, 0, obs), 1: StepMsg(2, 0, obs), 2: StepMsg(3, 0, obs)})
    learner.act({2: StepMsg(3, 1, obs, action=a)})  # slot 2: one row, then its sim dies
    for t in (1, 2, 3):
        out = learner.act({0: StepMsg(1, t, obs, action=a), 1: StepMsg(2, t, obs, action=a)})
    assert set(learner.held) == {0, 1} and learner.updates == 0 and learner.frames == 7
    assert learner.update_without([]) == {} and learner.update_without([0]) == {}  # slot 2 not quiet
    out = learner.update_without([2])
    assert learner.updates == 1 and set(out) == {0, 1} and not learner.held
    assert out[0].key == (1, 3) and out[1].key == (2, 3)
    assert learner.frames == 6 and learner.stats()["dropped_rows"] == 1 and learner.partial_updates == 1
    assert learner.storage.ptr.tolist() == [0, 0, 0]
    learner.act({2: StepMsg(9, 0, obs)})  # the slot's new sim starts an episode: a new share
    out = learner.act({2: StepMsg(9, 1, obs, action=a)})
    assert set(out) == {2} and learner.storage.ptr.tolist() == [0, 0, 1]
