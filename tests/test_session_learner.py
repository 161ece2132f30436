"""BatchSession (the learner node's batching and de-duplication) without DDS: a fake port records what
would be published, a fake learner (or a small real one) answers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ppod_ros.envs  # noqa: F401
from ppod_ros.algo.learner import Learner
from ppod_ros.core.config import ModelConfig, PPOConfig
from ppod_ros.core.protocol import ActionMsg, StepMsg
from ppod_ros.core.sessions.learner_batch import BatchSession, silence_diagnosis

WAIT = 0.01
NEVER = {"update_timeout": 0.0, "unheard_timeout": 0.0}  # no slot is ever left out


class FakePort:
    def __init__(self):
        self.published: list[tuple[int, ActionMsg, bool]] = []
        self.arms = 0
        self.cancels = 0

    def publish_action(self, slot, action, resend=False):
        self.published.append((slot, action, resend))

    def arm_flush(self):
        self.arms += 1

    def cancel_flush(self):
        self.cancels += 1

    def keys(self):
        return [(s, a.key) for s, a, _ in self.published]


class FakeLearner:
    """Answers every step with a distinct action, except keys in ``reject`` (dropped) and slots in
    ``hold`` (kept in ``held`` until an ``act`` with ``release`` set answers them too)."""

    def __init__(self):
        self.calls: list[dict[int, StepMsg]] = []
        self.held: dict[int, StepMsg] = {}
        self.reject: set[tuple[int, int]] = set()
        self.hold: set[int] = set()
        self.release = False
        self.done = False
        self._n = 0

    def _answer(self, m):
        self._n += 1
        return ActionMsg(m.episode, m.t, np.array([float(self._n)]))

    def act(self, msgs):
        self.calls.append(dict(msgs))
        out = {}
        for k, m in msgs.items():
            if m.key in self.reject:
                continue
            if k in self.hold:
                self.held[k] = m
                continue
            out[k] = self._answer(m)
        if self.release:
            out.update({k: self._answer(m) for k, m in self.held.items()})
            self.held.clear()
        return out


def step(ep, t, done=False):
    return StepMsg(ep, t, np.zeros(2, np.float32), terminated=done, action=None if t == 0 else np.array([0.0]))


def session(n=2, wait=WAIT, learner=None):
    learner = learner if learner is not None else FakeLearner()
    port = FakePort()
    return BatchSession(learner, n, wait, port, now=0.0, **NEVER), learner, port


def start_all(s, n, now=0.0):
    """Start an episode (uid 10 + slot) on every slot and flush, so every slot is awaited."""
    for k in range(n):
        s.offer(k, step(10 + k, 0), now)
    s.flush(now)
    assert s.awaited_slots == frozenset(range(n))


def test_full_batch_acts_at_once():
    s, learner, port = session(n=2)
    start_all(s, 2)
    learner.calls.clear()
    port.published.clear()
    s.offer(0, step(10, 1), 1.0)
    assert learner.calls == [] and port.published == []  # slot 1 is awaited
    cancels = port.cancels
    s.offer(1, step(11, 1), 1.001)
    assert [set(c) for c in learner.calls] == [{0, 1}]  # one act for both
    assert sorted(port.keys()) == [(0, (10, 1)), (1, (11, 1))]
    assert port.cancels == cancels + 1 and s.flush_deadline is None


def test_first_step_with_nothing_awaited_acts_at_once():
    s, learner, port = session(n=3)
    s.offer(2, step(7, 0), 0.0)
    assert port.keys() == [(2, (7, 0))] and port.arms == 0
    assert s.awaited_slots == {2}


def test_partial_batch_waits_for_the_flush():
    s, learner, port = session(n=3)
    start_all(s, 3)
    learner.calls.clear()
    port.published.clear()
    arms = port.arms
    s.offer(0, step(10, 1), 5.0)
    assert learner.calls == [] and port.arms == arms + 1
    assert s.flush_deadline == pytest.approx(5.0 + WAIT)
    s.offer(1, step(11, 1), 5.004)
    assert learner.calls == [] and port.arms == arms + 1  # not re-armed: the deadline is not pushed back
    assert s.flush_deadline == pytest.approx(5.0 + WAIT)
    s.flush(5.01)
    assert [set(c) for c in learner.calls] == [{0, 1}]
    assert sorted(port.keys()) == [(0, (10, 1)), (1, (11, 1))]
    assert s.flush_deadline is None
    s.flush(5.02)  # a flush with nothing ready acts on nothing
    assert len(learner.calls) == 1


def test_batch_wait_zero_acts_on_every_step():
    s, learner, port = session(n=2, wait=0.0)
    start_all(s, 2)
    learner.calls.clear()
    s.offer(0, step(10, 1), 1.0)
    assert [set(c) for c in learner.calls] == [{0}] and port.arms == 0


def test_duplicate_is_answered_again_with_the_same_action_and_counted():
    s, learner, port = session(n=1)
    s.offer(0, step(3, 0), 0.0)
    assert len(port.published) == 1
    _, first, resend = port.published[0]
    assert not resend
    s.offer(0, step(3, 0), 0.5)  # the source re-published after ros.resend_timeout
    assert len(learner.calls) == 1  # not acted on again
    assert len(port.published) == 2
    slot, again, resend = port.published[1]
    assert slot == 0 and again is first and resend
    assert s.duplicates == 1 and s.steps_in == 1
    assert s.stats(1.0)["duplicates"] == 1


def test_duplicate_of_a_held_step_is_counted_not_answered():
    s, learner, port = session(n=2)
    start_all(s, 2)
    learner.hold.add(0)
    s.offer(0, step(10, 1), 1.0)
    s.flush(1.01)
    assert 0 in learner.held and (0, (10, 1)) not in port.keys()
    n_pub = len(port.published)
    s.offer(0, step(10, 1), 2.0)
    assert s.duplicates == 1 and len(port.published) == n_pub  # the old (10, 0) answer is not re-sent


def test_stale_step_is_dropped():
    s, learner, port = session(n=1)
    for t in range(3):
        s.offer(0, step(4, t), float(t))
    assert len(learner.calls) == 3
    s.offer(0, step(4, 1), 3.0)  # a late re-publish of an older step
    assert len(learner.calls) == 3 and len(port.published) == 3 and s.duplicates == 0
    assert s.stale == 1 and s.stats(3.0)["stale"] == 1
    s.offer(0, step(5, 0), 4.0)  # an older t of another episode is not stale
    assert len(learner.calls) == 4 and port.keys()[-1] == (0, (5, 0)) and s.stale == 1


def test_second_step_for_a_ready_slot_answers_the_earlier_first():
    s, learner, port = session(n=2)
    start_all(s, 2)
    learner.calls.clear()
    s.offer(0, step(10, 1), 1.0)
    assert learner.calls == []  # waiting for slot 1
    s.offer(0, step(10, 1), 1.001)  # the same step again before the batch: nothing happens
    assert learner.calls == [] and s.duplicates == 0
    s.offer(0, step(20, 0), 1.002)  # a next step for slot 0 (its source restarted)
    assert [{k: m.key for k, m in c.items()} for c in learner.calls] == [{0: (10, 1)}]
    assert s.ready_slots == {0}  # the new one waits for the next batch (slot 1 still awaited)
    s.flush(1.01)
    assert [{k: m.key for k, m in c.items()} for c in learner.calls][-1] == {0: (20, 0)}


def test_slot_whose_episode_ended_is_not_awaited():
    s, learner, port = session(n=2)
    start_all(s, 2)
    s.offer(1, step(11, 1, done=True), 1.0)
    s.offer(0, step(10, 1), 1.0)  # completes the batch
    assert s.awaited_slots == {0}  # slot 1's next step comes after a reset
    learner.calls.clear()
    arms = port.arms
    s.offer(0, step(10, 2), 2.0)
    assert [set(c) for c in learner.calls] == [{0}] and port.arms == arms  # acted at once
    s.offer(1, step(12, 0), 3.0)  # slot 1's new episode: awaited again once answered
    assert s.awaited_slots == {0, 1}


def test_step_rejected_by_the_learner_does_not_count_as_received():
    s, learner, port = session(n=1)
    s.offer(0, step(6, 0), 0.0)
    learner.reject.add((6, 2))
    s.offer(0, step(6, 2, done=True), 1.0)
    assert s.awaited_slots == frozenset()  # handed over, rejected: not awaited
    s.offer(0, step(6, 2, done=True), 2.0)  # the same key again: handed to the learner, not a duplicate
    assert len(learner.calls) == 3 and s.duplicates == 0
    assert s.steps_in == 3  # steps_in counts every step handed over, rejected ones included
    learner.reject.clear()
    s.offer(0, step(6, 1), 3.0)  # not stale: the rejected t = 2 was not taken as the last one in
    assert port.keys()[-1] == (0, (6, 1))
    assert s.awaited_slots == {0}  # the rejected done flag was forgotten


def test_held_slots_are_not_awaited_and_are_answered_after_the_update():
    s, learner, port = session(n=2)
    start_all(s, 2)
    learner.hold.add(0)
    s.offer(0, step(10, 1), 1.0)
    s.offer(1, step(11, 1), 1.0)
    assert 0 in learner.held and s.awaited_slots == {1}
    assert s.stats(2.0)["held_slots"] == 1
    learner.calls.clear()
    arms = port.arms
    s.offer(1, step(11, 2), 2.0)
    assert [set(c) for c in learner.calls] == [{1}] and port.arms == arms  # no wait for the held slot
    learner.release = True  # slot 1's step completes the rollout: the update answers slot 0 too
    s.offer(1, step(11, 3), 3.0)
    assert {(0, (10, 1)), (1, (11, 3))} <= set(port.keys()[-2:])
    assert s.awaited_slots == {0, 1}


def test_held_done_step_is_not_awaited_after_release():
    s, learner, port = session(n=2)
    start_all(s, 2)
    learner.hold.add(0)
    s.offer(0, step(10, 1, done=True), 1.0)
    s.offer(1, step(11, 1), 1.0)
    learner.hold.clear()
    learner.release = True
    s.offer(1, step(11, 2), 2.0)
    assert (0, (10, 1)) in port.keys()
    assert s.awaited_slots == {1}  # slot 0 was answered, but its episode ended


def test_throughput_clock_and_stats():
    s, learner, port = session(n=1)
    assert s.t_first is None and s.elapsed(2.0) == pytest.approx(2.0)
    s.offer(0, step(1, 0), 3.0)
    s.offer(0, step(1, 1), 4.0)
    assert s.t_first == 3.0 and s.elapsed(5.0) == pytest.approx(2.0)
    st = s.stats(4.0)
    assert st["steps_in"] == 2 and st["steps_per_s"] == pytest.approx(0.5) and st["held_slots"] == 0


def test_slot_outside_range_is_refused():
    s, _, _ = session(n=2)
    with pytest.raises(ValueError):
        s.offer(2, step(1, 0), 0.0)


# -- with the real learner ---------------------------------------------------------------------------
def real_learner(n, num_steps):
    env = gym.make("ppod_ros/Corridor-v0")
    learner = Learner(
        env.observation_space,
        env.action_space,
        n,
        model=ModelConfig(),
        ppo=PPOConfig(num_steps=num_steps, num_minibatches=1, epochs=1),
        total_frames=10_000,
    )
    return learner, env


def obs_step(env, ep, t):
    return StepMsg(ep, t, np.zeros(env.observation_space.shape, np.float32), action=None if t == 0 else np.array([0.0]))


def test_real_learner_held_slot_is_not_awaited_until_the_update():
    learner, env = real_learner(2, 3)
    port = FakePort()
    s = BatchSession(learner, 2, WAIT, port, now=0.0, **NEVER)
    s.offer(0, obs_step(env, 1, 0), 0.0)
    s.offer(1, obs_step(env, 2, 0), 0.0)
    s.flush(0.01)
    assert sorted(port.keys()) == [(0, (1, 0)), (1, (2, 0))]
    for t in (1, 2, 3):  # slot 0 runs ahead alone (each step flushed): its share fills, t = 3 is held
        s.offer(0, obs_step(env, 1, t), float(t))
        s.flush(t + 0.01)
    assert 0 in learner.held and (0, (1, 3)) not in port.keys()
    assert s.awaited_slots == {1}
    arms = port.arms
    for t in (1, 2):
        s.offer(1, obs_step(env, 2, t), 10.0 + t)
        assert port.keys()[-1] == (1, (2, t))  # answered at once, no wait for the held slot
    assert port.arms == arms and learner.updates == 0
    s.offer(1, obs_step(env, 2, 3), 13.0)  # slot 1 full too: the update runs and answers both
    assert learner.updates == 1 and not learner.held
    assert set(port.keys()[-2:]) == {(0, (1, 3)), (1, (2, 3))}
    assert s.awaited_slots == {0, 1}
    s.offer(0, obs_step(env, 1, 3), 14.0)  # a duplicate of the released step: the update's answer again
    slot, action, resend = port.published[-1]
    assert slot == 0 and action.key == (1, 3) and resend and s.duplicates == 1


def test_real_learner_rejected_step_is_welcome_again():
    learner, env = real_learner(1, 64)
    port = FakePort()
    s = BatchSession(learner, 1, WAIT, port, now=0.0, **NEVER)
    s.offer(0, obs_step(env, 5, 0), 0.0)
    s.offer(0, obs_step(env, 5, 3), 1.0)  # does not follow (5, 0): the learner rejects it
    s.offer(0, obs_step(env, 5, 3), 2.0)
    assert learner.rejected["step"] == 2 and s.duplicates == 0 and port.keys() == [(0, (5, 0))]
    s.offer(0, obs_step(env, 5, 1), 3.0)
    assert port.keys()[-1] == (0, (5, 1))


def test_real_learner_start_sent_to_a_held_slot_replaces_the_held_step():
    """A new episode's t = 0 reaches a slot that holds an earlier step (its source gave that episode
    up: a restarted replay node): the start is held instead and answered by the update; the given-up
    step is never answered. A step of the old episode is still refused, and a refused step does not
    count as received (its re-sends would be taken for duplicates of an answer that never comes)."""
    learner, env = real_learner(2, 2)
    port = FakePort()
    s = BatchSession(learner, 2, 0.0, port, now=0.0, **NEVER)
    for t in range(3):  # slot 0 fills (2 rows) and its t = 2 is held
        s.offer(0, obs_step(env, 1, t), float(t))
    assert 0 in learner.held
    s.offer(0, obs_step(env, 1, 3), 2.5)  # refused: the held step is not answered yet
    assert learner.rejected["step"] == 1
    s.offer(0, obs_step(env, 7, 0), 3.0)  # the source moved on to episode 7
    assert learner.held[0][0].key == (7, 0) and learner.replaced_held == 1
    assert learner.storage.truncated[1, 0]  # the share ends at the given-up step, bootstrapped
    s.offer(0, obs_step(env, 7, 0), 3.5)  # its re-send: a duplicate of a held step, counted
    assert s.duplicates == 1
    for t in range(3):  # slot 1 fills: the update runs and answers (7, 0), never (1, 2)
        s.offer(1, obs_step(env, 2, t), 4.0 + t)
    assert learner.updates == 1 and (0, (7, 0)) in port.keys() and (0, (1, 2)) not in port.keys()
    s.offer(0, obs_step(env, 7, 1), 8.0)
    assert port.keys()[-1] == (0, (7, 1))


def test_real_learner_start_on_a_full_slot_after_a_restart_is_held_not_a_crash():
    """After drop_in_flight (a resumed learner node) a slot's share may be full with nothing held:
    its next episode's start is held (the step after it could not be stored)."""
    learner, env = real_learner(2, 2)
    for t in range(3):
        learner.act({0: obs_step(env, 1, t)})
    learner.drop_in_flight()
    assert learner.storage.env_full(0) and not learner.held
    assert learner.act({0: obs_step(env, 5, 0)}) == {} and learner.held[0][0].key == (5, 0)
    assert learner.storage.truncated[1, 0]
    for t in range(3):
        learner.act({1: obs_step(env, 2, t)})
    assert learner.updates == 1 and not learner.held


def test_real_learner_updates_without_a_slot_silent_for_update_timeout():
    learner, env = real_learner(2, 3)
    port = FakePort()
    s = BatchSession(learner, 2, WAIT, port, now=0.0, update_timeout=5.0, unheard_timeout=0.0)
    s.offer(0, obs_step(env, 1, 0), 0.0)
    s.offer(1, obs_step(env, 2, 0), 0.0)  # slot 1's source dies after its first step
    for t in (1, 2, 3):
        s.offer(0, obs_step(env, 1, t), float(t))
        s.flush(t + 0.01)
    assert 0 in learner.held and learner.updates == 0
    assert s.tick(4.9) == [] and learner.updates == 0  # slot 1 silent for 4.9 s: not yet
    assert s.tick(5.0) == [1]
    assert learner.updates == 1 and port.keys()[-1] == (0, (1, 3)) and not learner.held
    assert s.awaited_slots == {0}  # the silent slot is not waited for in the batches after
    assert s.tick(6.0) == []  # nothing held: nothing to do
    learner, env = real_learner(2, 3)
    never = BatchSession(learner, 2, WAIT, FakePort(), now=0.0, **NEVER)  # update_timeout 0: wait for every slot
    never.offer(0, obs_step(env, 1, 0), 0.0)
    never.offer(1, obs_step(env, 2, 0), 0.0)
    for t in (1, 2, 3):
        never.offer(0, obs_step(env, 1, t), float(t))
        never.flush(t + 0.01)
    assert 0 in learner.held and never.tick(1e9) == [] and learner.updates == 0


def test_a_slot_never_heard_holds_the_update_and_is_reported():
    """A sim that starts late (a loaded machine) is waited for, not dropped from the first update."""
    learner, env = real_learner(2, 3)
    s = BatchSession(learner, 2, WAIT, FakePort(), now=0.0, update_timeout=5.0, unheard_timeout=60.0)
    for t in range(4):
        s.offer(0, obs_step(env, 1, t), float(t))
        s.flush(t + 0.01)
    assert 0 in learner.held and learner.updates == 0
    assert s.unheard(4.9) == []  # not yet update_timeout since the start
    assert s.tick(59.0) == [] and learner.updates == 0  # slot 1 never heard: still awaited
    assert s.unheard(59.0) == [1]
    assert s.unheard_news(59.0) == [1] and s.unheard_news(59.1) == []  # reported once per change
    s.offer(1, obs_step(env, 2, 0), 59.5)  # it comes up: heard now, not reported any more
    assert s.unheard(59.6) == [] and 0 in learner.held
    for t in range(1, 4):  # the rest of its 3 rows, and the step after them that the update holds
        s.offer(1, obs_step(env, 2, t), 59.5 + t)
        s.flush(59.51 + t)
    assert learner.updates == 1 and not learner.held


def test_a_slot_never_heard_is_left_out_after_unheard_timeout():
    """A learner restarted while a sim machine is down must not wait for it for ever; a slot heard
    and then silent is still left out after update_timeout."""
    learner, env = real_learner(3, 3)
    s = BatchSession(learner, 3, WAIT, FakePort(), now=0.0, update_timeout=5.0, unheard_timeout=30.0)
    s.offer(2, obs_step(env, 3, 0), 0.0)  # slot 2 is heard once, then dies; slot 1 never comes
    for t in range(4):
        s.offer(0, obs_step(env, 1, t), float(t))
        s.flush(t + 0.01)
    assert s.tick(29.9) == [] and learner.updates == 0 and s.unheard(29.9) == [1]
    assert s.tick(30.0) == [1, 2] and learner.updates == 1 and not learner.held
    learner, env = real_learner(2, 3)
    forever = BatchSession(learner, 2, WAIT, FakePort(), now=0.0, update_timeout=5.0, unheard_timeout=0.0)
    for t in range(4):
        forever.offer(0, obs_step(env, 1, t), float(t))
        forever.flush(t + 0.01)
    assert forever.tick(1e9) == [] and learner.updates == 0 and forever.unheard(1e9) == [1]


def test_a_learner_that_hears_nothing_at_all_reports_the_silence_once():
    """No step from any slot, nothing held (a learner whose sources cannot reach it): reported once
    per silence after ``after`` s; time with a step held (the update) is not silence."""
    s, learner, _ = session(2)
    assert s.silent_news(59.0, 60.0) is None
    assert s.silent_news(60.5, 60.0) == pytest.approx(60.5)  # from the start: nothing ever heard
    assert s.silent_news(200.0, 60.0) is None  # once per silence
    s.offer(0, step(1, 0), 201.0)  # heard again: a later silence is news again
    s.flush(201.0 + WAIT)
    assert s.silent_news(260.0, 60.0) is None and s.silent_news(261.5, 60.0) == pytest.approx(60.5)
    assert s.silent_news(1e9, 0.0) is None  # after <= 0: never
    learner.hold = {0, 1}  # both slots held for the update: waiting, not silent
    s.offer(0, step(1, 1), 300.0)
    s.offer(1, step(2, 0), 300.0)
    for now in (330.0, 361.0, 400.0):
        assert s.silent_news(now, 60.0) is None
    learner.hold, learner.release = set(), True  # the update answers them; silence counts from here
    s.offer(0, step(1, 2), 400.5)
    s.flush(400.5 + WAIT)
    assert not learner.held and s.silent_news(460.0, 60.0) is None
    assert s.silent_news(461.0, 60.0) == pytest.approx(60.5)


def test_the_silence_diagnosis_names_what_is_missing():
    assert "is a sim_node running" in silence_diagnosis(0, 0, 8, replay_running=True)
    assert "no replay_node in the graph" in silence_diagnosis(8, 8, 8, replay_running=False)
    both = silence_diagnosis(8, 8, 8, replay_running=True)
    assert both.startswith("8/8 slots have a step publisher, 8/8 an action subscriber") and "transport" in both
