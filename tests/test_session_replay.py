"""ReplaySession (the replay node's per-slot state machine) without DDS: a fake port records what the
node would publish and call, a real Coordinator + ReplayStore decide the sources and record."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from ppod_ros.algo.replay import ReplayStore
from ppod_ros.algo.sources import Coordinator
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode
from ppod_ros.core.protocol import ActionMsg, StepMsg
from ppod_ros.core.sessions.replay_slots import RESET_TIMEOUT, WARN_INTERVAL, ReplaySession, SavePolicy

LOST, SLOT, RESEND = 15.0, 60.0, 2.0
UID = 1234


class FakePort:
    def __init__(self, ready: bool = True):
        self.ready = ready
        self.published: list[tuple[int, StepMsg]] = []
        self.resets: list[int] = []
        self.cancelled: list[int] = []
        self.cleared: list[int] = []
        self.rejected: list[tuple[str, str]] = []
        self.logs: list[tuple[str, str]] = []

    def publish_step(self, slot, step):
        self.published.append((slot, step))

    def request_reset(self, slot):
        if not self.ready:
            return False
        self.resets.append(slot)
        return True

    def cancel_reset(self, slot):
        self.cancelled.append(slot)

    def clear_pending(self, slot):
        self.cleared.append(slot)

    def reject(self, kind, detail):
        self.rejected.append((kind, detail))

    def log(self, level, text):
        self.logs.append((level, text))

    def keys(self):
        return [(k, s.key) for k, s in self.published]


class SpyCoordinator(Coordinator):
    """The real coordinator, counting the calls the session makes."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.calls: Counter = Counter()

    def observe_step(self, slot, msg):
        self.calls["observe_step"] += 1
        return super().observe_step(slot, msg)

    def observe_action(self, slot, msg):
        self.calls["observe_action"] += 1
        return super().observe_action(slot, msg)


def demo(T: int = 3) -> Episode:
    rng = np.random.default_rng(T)
    r = np.zeros(T)
    r[-1] = 1.0
    term = np.zeros(T, bool)
    term[-1] = True
    return Episode(
        obs=rng.normal(size=(T + 1, 3)).astype(np.float32),
        actions=np.arange(T, dtype=float)[:, None] + 1,
        rewards=r,
        terminated=term,
        truncated=np.zeros(T, bool),
        logps=rng.normal(size=T),
        values=np.zeros(T + 1),
        meta={"task": "unit"},
    )


def make(rho=0.0, phi=0.0, demos=(), num_slots=1, ready=True, **kw):
    store = ReplayStore(ReplayConfig(rho=rho, phi=phi, dv_capacity=4, dr_capacity=5), seed=0)
    for d in demos:
        store.add_demo(d)
    coord = SpyCoordinator(store, num_slots, seed=0, record=True)
    port = FakePort(ready)
    opts = dict(lost_timeout=LOST, slot_timeout=SLOT, resend_timeout=RESEND)
    opts.update(kw)
    sess = ReplaySession(num_slots, coord, port, now=0.0, **opts)
    return sess, coord, store, port


def step(t, uid=UID, reward=0.0, done=False):
    return StepMsg(
        episode=uid,
        t=t,
        obs=np.full(3, t, np.float32),
        reward=reward,
        terminated=done,
        action=None if t == 0 else np.array([1.0]),
        logp=0.0 if t == 0 else -0.5,
    )


def act(t, uid=UID, value=None):
    v = 0.1 * (t + 1) if value is None else value
    return ActionMsg(episode=uid, t=t, action=np.array([1.0]), logp=-0.5, value=v)


def start_live(sess, port, now=1.0, uid=UID):
    sess.learner_present(True)
    sess.tick(now)
    assert sess.state(0) == "resetting" and port.resets[-1] == 0
    sess.on_reset_answer(0, True, str(uid), now)
    assert sess.state(0) == "live" and sess.uid(0) == uid


def warnings(port):
    return [t for lv, t in port.logs if lv == "warning"]


# -- live episodes ------------------------------------------------------------------------------
def test_live_episode_from_reset_to_end_is_recorded():
    sess, coord, store, port = make()
    start_live(sess, port)
    for t in range(3):
        sess.on_step(0, step(t, reward=1.0 if t == 2 else 0.0, done=t == 2), 2.0 + t)
        sess.on_action(0, act(t), 2.5 + t)
        if t < 2:
            assert coord.live_episodes == 0 and sess.state(0) == "live"
    # the answer to the terminal step (it carries V(s_T)) ended the episode and started the next
    assert coord.live_episodes == 1
    assert store.stats()["dr_size"] == 1
    ep = store.dr_episodes()[0]
    assert ep.meta["episode_uid"] == UID and len(ep) == 2
    assert np.allclose(ep.values, [0.1, 0.2, 0.3])
    assert port.resets == [0, 0] and sess.state(0) == "resetting" and sess.uid(0) is None
    assert port.published == []  # live steps are the simulator's to publish


def test_a_live_episode_not_seen_from_t0_is_not_recorded():
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(1), 2.0)
    assert [k for k, _ in port.rejected] == ["not_pending"]
    assert sess.last_step(0) == (UID, 1) and coord.calls["observe_step"] == 0  # followed, not recorded


def test_reset_answer_from_within_request_reset():
    sess, _, _, port = make()

    def answer_now(slot):
        sess.on_reset_answer(slot, True, "77", 1.0)
        return True

    port.request_reset = answer_now
    sess.learner_present()
    sess.tick(1.0)
    assert sess.state(0) == "live" and sess.uid(0) == 77


# -- replayed episodes ----------------------------------------------------------------------------
def test_replayed_dr_episode_served_in_lockstep_and_restarted():
    d = demo(T=3)
    sess, coord, _, port = make(rho=1.0, demos=[d])
    sess.learner_present()
    sess.tick(1.0)
    assert sess.state(0) == "replay" and port.resets == []
    uid = sess.uid(0)
    assert port.keys() == [(0, (uid, 0))] and np.array_equal(port.published[0][1].obs, d.obs[0])
    assert sess.is_own(0, uid) and not sess.is_own(0, uid + 1) and not sess.is_own(0, UID)
    for t in range(3):
        assert len(port.published) == t + 1  # lockstep: nothing ahead of the answer
        sess.on_action(0, ActionMsg(uid, t, action=np.array([9.0]), logp=-3.0, value=0.5), 2.0 + t)
        s = port.published[-1][1]
        assert s.key == (uid, t + 1)
        assert s.logp == 0.0 and s.action.tolist() == d.actions[t].tolist()  # the recorded action, not ours
        assert s.reward == d.rewards[t] and np.array_equal(s.obs, d.obs[t + 1])
    assert port.published[-1][1].terminated and len(port.published) == 4
    sess.on_action(0, ActionMsg(uid, 3, value=0.5), 6.0)  # the answer to the last step ends it
    assert len(port.published) == 5
    new = port.published[-1][1]
    assert new.t == 0 and new.episode != uid and sess.uid(0) == new.episode
    assert not sess.is_own(0, uid)
    assert coord.source_counts[0]["dr"] == 2 and coord.replayed_frames == 3 and coord.live_episodes == 0


def test_the_replay_nodes_diagnostics_count_each_slots_sources_and_list_dv_priorities():
    import dataclasses
    import json

    d = demo(T=3)
    sess, coord, store, _ = make(rho=0.5, phi=0.5, demos=[d], num_slots=3)
    sess.learner_present()
    sess.tick(1.0)  # each slot starts an episode: a D_R replay or a live one (D_V is empty)
    failure = dataclasses.replace(d, rewards=np.zeros(3), values=np.array([0.2, 0.7, 0.1, 0.0]))
    assert store.add_episode(failure) == "dv"
    diag = coord.diagnostics()
    for slot in range(3):
        started = "dr" if sess.state(slot) == "replay" else "live"
        assert {k: diag[f"slot{slot}/{k}"] for k in ("live", "dr", "dv")} == {
            k: int(k == started) for k in ("live", "dr", "dv")
        }, slot
    assert json.loads(diag["dv_priorities"]) == [0.7]  # a JSON list, so readers of numbers skip it
    stats = coord.stats()  # compared as JSON: no success yet, so the rates are NaN
    assert json.dumps({k: diag[k] for k in stats}, sort_keys=True) == json.dumps(stats, sort_keys=True)


def test_replay_resent_after_resend_timeout_and_abandoned_after_slot_timeout():
    sess, coord, _, port = make(rho=1.0, demos=[demo()])
    sess.learner_present()
    sess.tick(1.0)
    first = port.published[0][1]
    sess.tick(1.0 + RESEND)  # not yet: strictly more than resend_timeout
    assert len(port.published) == 1
    sess.tick(1.0 + RESEND + 0.01)
    assert len(port.published) == 2 and port.published[1][1] is first
    sess.tick(1.0 + RESEND + 0.5)
    assert len(port.published) == 2  # the resend restarted the timer
    sess.tick(1.0 + 2 * RESEND + 0.02)
    assert len(port.published) == 3 and sess.stats()["session/resends"] == 2
    # an answer serves the next step and restarts the timer from there
    sess.on_action(0, act(0, uid=first.episode), 6.0)
    assert port.published[-1][1].key == (first.episode, 1)
    sess.tick(6.0 + RESEND - 0.01)
    assert len(port.published) == 4
    # no answer at all for slot_timeout: abandoned, a new episode starts
    sess.tick(6.0 + SLOT + 0.01)
    assert any("abandoned" in w for w in warnings(port)) and port.cleared == [0]
    assert port.published[-1][1].t == 0 and port.published[-1][1].episode != first.episode
    assert coord.source_counts[0]["dr"] == 2


def test_replay_without_resend_timeout_never_resends():
    sess, _, _, port = make(rho=1.0, demos=[demo()], resend_timeout=0.0)
    sess.learner_present()
    sess.tick(1.0)
    sess.tick(30.0)
    assert len(port.published) == 1


# -- stashes -----------------------------------------------------------------------------------
def test_steps_before_the_reset_answer_are_stashed_and_replayed_in_t_order():
    sess, coord, _, port = make()
    sess.learner_present()
    sess.tick(1.0)
    for s in (step(1), step(0), step(0), step(0, uid=999)):  # out of order, a re-send, a foreign one
        sess.on_step(0, s, 1.1)
    assert sess.state(0) == "resetting" and coord.calls["observe_step"] == 0
    sess.on_reset_answer(0, True, str(UID), 1.2)
    rec = coord.recorders[0]
    assert sess.state(0) == "live" and sess.last_step(0) == (UID, 1)
    assert rec.uid == UID and rec.t == 1 and rec.n_aborted == 0
    assert coord.calls["observe_step"] == 2 and sess.stats()["session/heartbeats"] == 1
    assert port.rejected == []


def test_only_the_last_stashed_steps_are_kept_and_an_episode_begun_unseen_is_followed_to_its_end():
    sess, coord, store, port = make(stash_limit=16)
    sess.learner_present()
    sess.tick(1.0)
    for t in range(20):
        sess.on_step(0, step(t), 1.1)
    sess.on_reset_answer(0, True, str(UID), 1.2)
    # t = 0..3 were dropped: the episode cannot be recorded (one rejection), but it is followed
    assert len(port.rejected) == 1 and "t = 4" in port.rejected[0][1]
    assert sess.state(0) == "live" and sess.last_step(0) == (UID, 19) and coord.calls["observe_step"] == 0
    sess.on_action(0, act(19), 1.3)
    sess.on_step(0, step(20, reward=1.0, done=True), 1.4)
    sess.on_action(0, act(20), 1.5)  # its end: dropped as lost at once, the slot starts over
    st = sess.stats()
    assert st["session/unrecorded"] == 1 and st["session/lost"] == 1 and sess.state(0) == "resetting"
    assert coord.live_episodes == 0 and store.stats()["dr_size"] == 0 and coord.calls["observe_action"] == 0


def test_a_full_answer_stash_drops_the_oldest_so_the_episode_end_is_kept():
    sess, coord, store, port = make(answer_stash_limit=2)
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_action(0, act(0), 2.05)
    for t in (1, 2, 3):  # the recorder lags: three answers overtake their steps, two are kept
        sess.on_action(0, act(t), 2.1)
    assert sess.stats()["session/answers_stash_full"] == 1
    sess.on_step(0, step(1), 2.2)
    sess.on_step(0, step(2), 2.3)
    sess.on_step(0, step(3, reward=1.0, done=True), 2.4)  # its answer was kept: the episode ends
    assert coord.live_episodes == 1 and sess.state(0) == "resetting"
    ep = store.dr_episodes()[0]
    assert np.isnan(ep.values[1]) and np.allclose(ep.values[[0, 2, 3]], [0.1, 0.3, 0.4])  # a_1's was dropped


def test_answers_that_overtake_their_step_are_stashed():
    sess, coord, store, port = make()
    sess.learner_present()
    sess.tick(1.0)
    sess.on_action(0, act(0, value=0.7), 1.1)  # before the reset answer and before its step
    sess.on_reset_answer(0, True, str(UID), 1.2)
    sess.on_step(0, step(0), 1.3)
    assert coord.calls["observe_action"] == 1  # consumed as soon as its step came
    sess.on_step(0, step(1), 1.4)
    sess.on_action(0, act(2, value=0.9), 1.5)  # overtook step 2 (the terminal one)
    assert coord.calls["observe_action"] == 1 and coord.live_episodes == 0
    sess.on_action(0, act(1, value=0.8), 1.6)
    sess.on_step(0, step(2, reward=1.0, done=True), 1.7)  # ... and ends the episode on arrival
    assert coord.live_episodes == 1 and sess.state(0) == "resetting"
    assert np.allclose(store.dr_episodes()[0].values, [0.7, 0.8, 0.9])


def test_an_answer_overtaken_by_the_next_step_still_records_its_value():
    sess, coord, store, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_step(0, step(1, reward=1.0, done=True), 2.1)  # the sim's next step was faster than our copy of a_0
    sess.on_action(0, act(0, value=0.4), 2.2)
    assert coord.live_episodes == 0 and sess.state(0) == "live"
    sess.on_action(0, act(1, value=0.6), 2.3)
    assert coord.live_episodes == 1
    assert np.allclose(store.dr_episodes()[0].values, [0.4, 0.6])


def test_stash_replay_stops_when_a_stashed_answer_ends_the_episode():
    sess, coord, _, port = make()
    sess.learner_present()
    sess.tick(1.0)
    for m in (step(0), act(0), step(1, reward=1.0, done=True), act(1), step(1, reward=1.0, done=True)):
        (sess.on_step if isinstance(m, StepMsg) else sess.on_action)(0, m, 1.1)
    sess.on_reset_answer(0, True, str(UID), 1.2)
    assert coord.live_episodes == 1 and sess.state(0) == "resetting"
    # the re-sent terminal step is not fed to the next episode (it would be rejected there)
    assert port.rejected == []


# -- duplicates ----------------------------------------------------------------------------------
def test_duplicates_and_resends_are_ignored():
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_step(0, step(0), 3.0)  # the sim re-publishes its unanswered step
    rec = coord.recorders[0]
    assert rec.t == 0 and rec.n_aborted == 0 and coord.calls["observe_step"] == 1
    sess.on_action(0, act(0), 3.5)
    sess.on_action(0, act(0), 4.0)  # the learner re-sends its answer
    assert coord.calls["observe_action"] == 1
    sess.on_step(0, step(1, reward=1.0, done=True), 4.5)
    sess.on_action(0, act(1), 5.0)
    assert coord.live_episodes == 1
    sess.on_reset_answer(0, True, "5678", 5.1)
    sess.on_action(0, act(1), 5.2)  # a re-sent answer for the episode that is over
    sess.on_step(0, step(1, reward=1.0, done=True), 5.3)  # and its re-published last step
    assert coord.live_episodes == 1 and coord.source_counts[0]["live"] == 2
    assert sess.state(0) == "live" and sess.last_step(0) is None and port.rejected == []


def test_replay_ignores_duplicate_and_early_answers():
    sess, _, _, port = make(rho=1.0, demos=[demo()])
    sess.learner_present()
    sess.tick(1.0)
    uid = sess.uid(0)
    sess.on_action(0, act(2, uid=uid), 1.1)  # for a step not served yet
    assert len(port.published) == 1
    sess.on_action(0, act(0, uid=uid), 1.2)
    sess.on_action(0, act(0, uid=uid), 1.3)  # re-sent
    assert [s.t for _, s in port.published] == [0, 1]
    sess.on_step(0, port.published[-1][1], 1.4)  # our own step echoed back changes nothing
    assert [s.t for _, s in port.published] == [0, 1] and sess.state(0) == "replay"


# -- resets --------------------------------------------------------------------------------------
def test_reset_timeout_cancels_and_retries_with_a_doubling_wait():
    from ppod_ros.core.sessions.replay_slots import FIRST_RESET_TIMEOUT

    sess, _, _, port = make()
    sess.learner_present()
    sess.tick(1.0)
    sess.tick(1.0 + FIRST_RESET_TIMEOUT)  # not yet: strictly more than the timeout
    assert sess.state(0) == "resetting" and port.cancelled == []
    sess.tick(1.0 + FIRST_RESET_TIMEOUT + 0.01)
    assert port.cancelled == [0] and sess.state(0) == "waiting_sim" and port.resets == [0]
    assert any("no answer from the reset service" in w for w in warnings(port))
    sess.on_reset_answer(0, True, str(UID), 1.0 + FIRST_RESET_TIMEOUT + 0.02)  # the cancelled request's answer, late
    assert sess.state(0) == "waiting_sim"
    # each unanswered try waits twice as long as the one before, up to RESET_TIMEOUT
    t, waits = round(1.0 + FIRST_RESET_TIMEOUT + 0.05, 2), []
    for _ in range(5):
        sess.tick(t)
        assert sess.state(0) == "resetting"
        start, n = t, len(port.cancelled)
        while len(port.cancelled) == n:
            t = round(t + 0.01, 2)
            sess.tick(t)
        waits.append(round(t - start, 1))
        t = round(t + 0.01, 2)
    assert waits == [min(RESET_TIMEOUT, FIRST_RESET_TIMEOUT * 2**i) for i in range(1, 6)]
    assert sess.stats()["session/reset_timeouts"] == 6
    sess.tick(t)
    sess.on_reset_answer(0, True, str(UID), t)  # an answer: the next reset starts at the short wait again
    assert sess.state(0) == "live" and sess._slots[0].reset_tries == 0


def test_reset_waits_for_the_service_and_retries_failures():
    sess, _, _, port = make(ready=False)
    sess.learner_present()
    sess.tick(1.0)
    sess.tick(1.1)
    assert sess.state(0) == "waiting_sim" and port.resets == []
    port.ready = True
    sess.tick(1.2)
    assert sess.state(0) == "resetting" and port.resets == [0]
    sess.on_reset_answer(0, False, "env crashed", 1.3)
    assert sess.state(0) == "waiting_sim" and any("env crashed" in w and "again in 0.5 s" in w for w in warnings(port))
    sess.tick(1.4)
    sess.tick(1.79)
    assert port.resets == [0]  # a refusal is not asked again at once
    sess.tick(1.81)
    assert sess.state(0) == "resetting" and port.resets == [0, 0]
    sess.on_reset_answer(0, True, "not a uid", 1.9)
    assert sess.state(0) == "waiting_sim" and sess._slots[0].retry_at == pytest.approx(2.9)  # twice the wait
    sess.tick(2.89)
    assert port.resets == [0, 0]
    sess.tick(2.91)
    sess.on_reset_answer(0, True, str(UID), 3.0)
    assert sess.state(0) == "live" and port.resets == [0, 0, 0] and sess._slots[0].reset_refusals == 0
    assert sess.stats()["session/reset_failures"] == 2


def test_a_simulator_that_refuses_every_reset_is_asked_less_and_less_and_logged_sparingly():
    sess, _, _, port = make()
    sess.learner_present()
    t, asked = 1.0, []
    while t < 120.0:
        sess.tick(t)
        if sess.state(0) == "resetting":
            asked.append(t)
            sess.on_reset_answer(0, False, "physics server lost", t)
        t = round(t + 0.1, 1)
    gaps = np.diff(asked)
    assert len(asked) < 35 and gaps.max() == pytest.approx(RESET_TIMEOUT, abs=0.11)  # not 10 a second
    assert len([w for w in warnings(port) if "physics server lost" in w]) <= 120 / WARN_INTERVAL + 1


def test_the_reset_timeout_does_not_overflow_after_very_many_tries():
    sess, _, _, port = make()
    sess.learner_present()
    sess.tick(1.0)
    sess._slots[0].reset_tries = 5000  # a listed service that never answers, for hours
    sess.tick(1.0 + RESET_TIMEOUT + 0.01)  # an OverflowError before
    assert sess.state(0) == "waiting_sim" and port.cancelled == [0]


# -- liveness ------------------------------------------------------------------------------------
def test_heartbeat_loss_drops_the_episode_and_restarts_the_slot():
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_action(0, act(0), 2.0)
    for now in (10.0, 20.0):
        sess.on_step(0, step(0), now)  # re-published: proves the source alive
    sess.tick(20.0 + LOST - 0.1)
    assert sess.state(0) == "live" and coord.lost_episodes == 0
    sess.tick(20.0 + LOST + 0.1)
    assert coord.lost_episodes == 1 and port.cleared == [0]
    assert any("source lost" in w and "nothing heard" in w for w in warnings(port))
    assert sess.state(0) == "resetting" and port.resets == [0, 0] and coord.source_counts[0]["live"] == 2


def test_re_published_steps_are_heartbeats_not_progress():
    sess, coord, _, port = make(slot_timeout=30.0)
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    for now in np.arange(7.0, 40.0, 5.0):
        sess.on_step(0, step(0), float(now))
        sess.tick(float(now))
    assert coord.lost_episodes == 1
    assert any("no progress" in w for w in warnings(port))


def test_a_long_learner_update_is_not_a_lost_source():
    """While the learner owes the answer (a PPO update), silence is not the source's fault, even
    if its re-sends queue unheard behind the update; no progress for slot_timeout still counts."""
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)  # the learner holds this step through its update
    sess.tick(2.0 + LOST + 5.0)
    assert sess.state(0) == "live" and coord.lost_episodes == 0
    sess.on_action(0, act(0), 30.0)  # the update is over: from now on the source owes step 1
    sess.tick(30.0 + LOST - 0.1)
    assert sess.state(0) == "live" and coord.lost_episodes == 0
    sess.tick(30.0 + LOST + 0.1)
    assert coord.lost_episodes == 1 and any("nothing heard" in w for w in warnings(port))


def test_a_learner_that_never_answers_still_ends_the_episode_after_slot_timeout():
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.tick(2.0 + SLOT - 0.1)
    assert coord.lost_episodes == 0
    sess.tick(2.0 + SLOT + 0.1)
    assert coord.lost_episodes == 1 and any("no progress" in w for w in warnings(port))


def _update(sess, start, end, step=1.0):
    """The learner in a PPO update from ``start`` to ``end``, saying so every ``step`` s, ticked."""
    t = start
    while t < end:
        sess.learner_updating(True, t)
        sess.tick(t)
        t += step
    sess.learner_updating(False, end)


def test_an_update_longer_than_slot_timeout_abandons_no_slot_the_learner_owes():
    """A full arena's update on a busy machine can pass slot_timeout; the learner says it is in one
    (its /diagnostics 'updating', every second), and the slots it owes wait, live and replayed
    alike: the update's time is left out of their no-progress clock."""
    live, c_live, _, p_live = make()
    start_live(live, p_live)
    live.on_step(0, step(0), 1.5)  # the learner holds it through the update
    replay, c_replay, _, p_replay = make(rho=1.0, demos=[demo()])
    replay.learner_present()
    replay.tick(1.5)  # serves the demonstration's first step
    assert replay.state(0) == "replay"
    start, end = 1.5 + SLOT / 2, 1.5 + SLOT / 2 + 3 * SLOT  # half its time gone before the update
    for sess in (live, replay):
        _update(sess, start, end)
        sess.tick(end + SLOT / 2 - 0.5)  # 0.5 s before 60 s of the slot's own time
    assert c_live.lost_episodes == 0 and live.state(0) == "live"
    assert replay.state(0) == "replay" and not any("abandoned" in w for w in warnings(p_replay))
    for sess in (live, replay):
        sess.tick(end + SLOT / 2 + 0.6)  # 60 s of its own time: given up (a restarted clock would wait 30 s more)
    assert c_live.lost_episodes == 1 and any("abandoned" in w for w in warnings(p_replay))


def test_a_slot_never_answered_is_abandoned_through_many_short_updates():
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 1.0)  # never answered (the learner dropped it)
    t = 1.0
    while coord.lost_episodes == 0 and t < 10 * SLOT:
        _update(sess, t + 2.0, t + 5.0)  # an update of 3 s every 5 s: the slot's own time still runs
        sess.tick(t + 5.0)
        t += 5.0
    assert coord.lost_episodes == 1 and SLOT * 1.5 < t < SLOT * 3.5  # 60 s of its own time: about 150 s


def test_a_learner_that_dies_in_its_update_is_not_waited_for_long():
    from ppod_ros.core.sessions.replay_slots import UPDATE_LIMIT, UPDATING_STALE

    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.learner_updating(True, 2.0)
    sess.learner_updating(True, 12.0)  # ... and then nothing more: it died at about 12 s
    sess.tick(12.0 + UPDATING_STALE + 0.1)
    sess.tick(2.0 + 10.0 + SLOT - 0.5)
    assert coord.lost_episodes == 0  # its last 10 s in the update do not count
    sess.tick(2.0 + 10.0 + SLOT + 0.5)
    assert coord.lost_episodes == 1
    # an update said to go on for ever stops pausing the clocks after UPDATE_LIMIT slot time-outs
    again, c2, _, p2 = make()
    start_live(again, p2)
    again.on_step(0, step(0), 2.0)
    _update(again, 2.5, 2.5 + UPDATE_LIMIT * SLOT + 2 * SLOT, step=2.0)
    assert c2.lost_episodes == 1 and any("no progress" in w for w in warnings(p2))


def test_an_update_spares_only_the_slots_whose_answer_the_learner_owes():
    sess, coord, _, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_action(0, act(0), 2.1)  # answered: the source owes step 1, and says nothing
    sess.learner_updating(True, 2.2)
    sess.tick(2.1 + LOST + 0.1)
    assert coord.lost_episodes == 1 and any("nothing heard" in w for w in warnings(port))


def test_lost_source_warnings_are_throttled():

    n = 5
    sess, coord, _, port = make(num_slots=n)
    sess.learner_present(True)
    sess.tick(1.0)
    for k in range(n):
        sess.on_reset_answer(k, True, str(UID + k), 1.0)
        sess.on_step(k, step(0, uid=UID + k), 2.0)
        sess.on_action(k, act(0, uid=UID + k), 2.0)
    sess.tick(2.0 + LOST + 0.1)  # every slot's source is gone at once
    assert coord.lost_episodes == n
    lost = [w for w in warnings(port) if "source lost" in w]
    assert len(lost) == 1  # one line, not one per slot
    for k in range(n):
        sess.on_reset_answer(k, True, str(UID + 100 + k), 20.0)
        sess.on_step(k, step(0, uid=UID + 100 + k), 20.0)
        sess.on_action(k, act(0, uid=UID + 100 + k), 20.0)
    sess.tick(20.0 + max(LOST, WARN_INTERVAL) + 0.1)
    lost = [w for w in warnings(port) if "source lost" in w]
    assert len(lost) == 2 and f"({n - 1} more like it" in lost[1]


def test_a_restarted_simulator_drops_the_episode_at_once_and_resets_with_a_short_timeout():
    from ppod_ros.core.sessions.replay_slots import FIRST_RESET_TIMEOUT

    sess, coord, store, port = make()
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_action(0, act(0), 2.1)
    sess.on_step(0, step(1), 2.2)  # mid-episode; then the sim is killed and respawned
    sess.on_source_restarted(0, 3.0)  # long before lost_timeout (15 s)
    assert sess.stats()["session/source_restarts"] == 1 and sess.stats()["session/lost"] == 1
    assert store.stats()["dv_size"] == 0 and coord.live_episodes == 0  # the partial episode is gone
    assert sess.state(0) == "resetting" and port.resets == [0, 0] and port.cleared == [0]
    assert any("restarted simulator" in w for w in warnings(port))
    # the first request (or its answer) may be lost: retried after the short timeout ...
    sess.tick(3.0 + FIRST_RESET_TIMEOUT + 0.05)
    assert port.cancelled == [0] and sess.state(0) == "waiting_sim"
    sess.tick(4.2)
    assert sess.state(0) == "resetting" and port.resets == [0, 0, 0]
    # ... and the next one waits twice as long (a slow reset is not asked again and again)
    sess.tick(4.2 + FIRST_RESET_TIMEOUT + 0.5)
    assert sess.state(0) == "resetting" and port.cancelled == [0]
    sess.tick(4.2 + 2 * FIRST_RESET_TIMEOUT + 0.05)
    assert port.cancelled == [0, 0]


def test_a_restarted_simulator_while_resetting_is_asked_again_and_replays_go_on():
    sess, _, _, port = make()
    sess.learner_present()
    sess.tick(1.0)
    assert sess.state(0) == "resetting"
    sess.on_source_restarted(0, 1.5)  # the request went to the dead simulator
    assert port.cancelled == [0] and port.resets == [0, 0] and sess.state(0) == "resetting"
    sess.on_reset_answer(0, True, str(UID), 1.6)
    assert sess.state(0) == "live"

    sess, _, _, port = make(rho=1.0, demos=[demo()])
    sess.learner_present()
    sess.tick(1.0)
    assert sess.state(0) == "replay"
    sess.on_source_restarted(0, 2.0)  # a replay does not involve the simulator
    assert sess.state(0) == "replay" and port.resets == [] and "session/lost" not in sess.stats()


def test_inputs_for_other_episodes_and_a_full_stash_are_counted():
    sess, _, _, port = make(answer_stash_limit=2)
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.on_action(0, act(0, uid=UID + 1), 2.1)  # a bad uid
    sess.on_step(0, step(0, uid=UID + 1), 2.2)  # a step of an episode the slot does not run
    for t in (1, 2, 3):  # answers for steps not seen yet: the stash keeps two, the oldest goes
        sess.on_action(0, act(t), 2.3)
    st = sess.stats()
    assert st["session/answers_other_episode"] == 1 and st["session/steps_other_episode"] == 1
    assert st["session/actions_stashed"] == 3 and st["session/answers_stash_full"] == 1


def test_without_resends_silence_is_not_loss():
    sess, coord, _, port = make(resend_timeout=0.0)
    start_live(sess, port)
    sess.on_step(0, step(0), 2.0)
    sess.tick(2.0 + LOST + 1.0)
    assert sess.state(0) == "live" and coord.lost_episodes == 0
    sess.tick(2.0 + SLOT + 0.1)  # slot_timeout still applies
    assert coord.lost_episodes == 1


# -- the learner ---------------------------------------------------------------------------------
def test_no_episode_before_the_learner_is_there():
    sess, coord, _, port = make(num_slots=2, save_every_s=120.0)
    for now in (0.1, 5.0, 10.0):
        sess.tick(now)
    assert port.resets == [] and port.logs == [] and sess.stats()["slot0/state"] == "idle"
    assert sum(sum(c.values()) for c in coord.source_counts) == 0
    sess.tick(10.5)
    sess.tick(11.0)
    assert port.logs == [("info", "waiting for the learner (no publisher on the action topics yet)")]
    sess.learner_present(False)
    sess.tick(11.5)
    assert port.resets == [] and not sess.save_due(500.0)  # nothing to save before the learner
    sess.on_action(1, act(0), 12.0)  # any answer proves the learner is there
    sess.tick(12.1)
    assert port.resets == [0, 1] and sess.stats()["slot1/state"] == "resetting"


# -- saving ---------------------------------------------------------------------------------------
def test_save_policy_arithmetic():
    p = SavePolicy(every_episodes=3, every_s=120.0, min_interval=10.0, now=0.0)
    assert not p.episodes_due(2, 50.0)
    assert not p.episodes_due(3, 9.9)  # enough episodes, too soon
    assert p.episodes_due(3, 10.0)
    p.mark_saved(3, 10.0)
    assert not p.episodes_due(5, 30.0) and not p.episodes_due(6, 19.9) and p.episodes_due(6, 20.0)
    assert not p.time_due(130.0) and p.time_due(130.01)  # strictly more than every_s
    off = SavePolicy(every_episodes=0, every_s=0.0, now=0.0)
    assert not off.episodes_due(10**6, 1e9) and not off.time_due(1e9)


def run_live_episode(sess, uid, now):
    sess.on_reset_answer(0, True, str(uid), now)
    sess.on_step(0, step(0, uid=uid), now)
    sess.on_action(0, act(0, uid=uid), now)
    sess.on_step(0, step(1, uid=uid, done=True), now)
    sess.on_action(0, act(1, uid=uid), now)


@pytest.mark.parametrize("every_s", [0.0, 120.0])
def test_session_save_triggers(every_s):
    sess, coord, _, port = make(save_every_episodes=1, save_every_s=every_s)
    sess.learner_present()
    sess.tick(1.0)
    run_live_episode(sess, 1, 5.0)
    assert coord.live_episodes == 1
    assert not sess.save_due(5.0) and not sess.save_due(20.0)  # too soon when it ended; decided then
    run_live_episode(sess, 2, 12.0)
    assert sess.save_due(12.0) and sess.save_due(12.5)  # held until the node saves
    sess.mark_saved(12.5)
    assert not sess.save_due(13.0) and sess.save_policy.saved_at_episodes == 2
    assert sess.save_due(12.5 + 120.1) == (every_s > 0)


# -- reporting and layering ---------------------------------------------------------------------
def test_stats_report_every_slot():
    sess, _, _, port = make(rho=1.0, demos=[demo()], num_slots=3)
    assert {sess.stats()[f"slot{k}/state"] for k in range(3)} == {"idle"}
    sess.learner_present()
    sess.tick(1.0)
    st = sess.stats()
    assert [st[f"slot{k}/state"] for k in range(3)] == ["replay"] * 3
    assert sorted(k for k, _ in port.published) == [0, 1, 2]


def test_the_session_imports_no_ros():
    code = (
        "import sys, ppod_ros.core.sessions.replay_slots; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'rclpy' or m.startswith('ppod_ros.ros')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_live_record_survives_a_restart_through_the_saved_store(tmp_path):
    """The success window and the live counts go into the store's extra and come back, so that a
    restarted replay node (or trainer) reports the same success rate, and a restored episode count
    does not make the first episode after the restart trigger a save."""
    from ppod_ros.algo.replay.persistence import load_store

    sess, coord, store, port = make(save_every_episodes=3, min_save_interval=0.0)
    sess.learner_present()
    sess.tick(1.0)
    for k in range(4):  # two successes, two failures
        uid = UID + k
        sess.on_reset_answer(0, True, str(uid), 2.0 + k)
        sess.on_step(0, step(0, uid=uid), 2.0 + k)
        sess.on_action(0, act(0, uid=uid), 2.0 + k)
        sess.on_step(0, step(1, uid=uid, reward=float(k % 2), done=True), 2.0 + k)
        sess.on_action(0, act(1, uid=uid), 2.0 + k)
    assert coord.live_episodes == 4 and coord.success_rate() == 0.5 and coord.live_frames == 4
    store.extra["live"] = coord.live_state()
    store.save(tmp_path)
    again = load_store(tmp_path)
    restored = SpyCoordinator(again, 1, seed=0, record=True, window=100)
    restored.load_live_state(again.extra["live"])
    assert list(restored.live_results) == list(coord.live_results)
    assert (restored.live_episodes, restored.live_frames, restored.replayed_frames) == (4, 4, 0)
    assert restored.success_rate() == 0.5 and restored.mean_length() == 1.0
    opts = dict(lost_timeout=LOST, slot_timeout=SLOT, resend_timeout=RESEND)
    fresh = ReplaySession(1, restored, FakePort(), now=0.0, save_every_episodes=3, min_save_interval=0.0, **opts)
    assert not fresh.save_policy.episodes_due(restored.live_episodes + 2, 10.0)
    assert fresh.save_policy.episodes_due(restored.live_episodes + 3, 10.0)


def test_the_episode_counts_by_source_survive_a_restart_through_the_saved_store(tmp_path):
    """``episodes_live`` and each slot's ``slot<k>/live`` (``ppod view`` plots them) go on after a
    restart: they are the scheduler's counts, which persist saves, not a second tally that restarts at 0."""
    from ppod_ros.algo.replay.persistence import load_store

    sess, coord, store, port = make(save_every_episodes=3, min_save_interval=0.0)
    sess.learner_present()
    sess.tick(1.0)
    for k in range(3):
        uid = UID + k
        sess.on_reset_answer(0, True, str(uid), 2.0 + k)
        sess.on_step(0, step(0, uid=uid), 2.0 + k)
        sess.on_action(0, act(0, uid=uid), 2.0 + k)
        sess.on_step(0, step(1, uid=uid, done=True), 2.0 + k)
        sess.on_action(0, act(1, uid=uid), 2.0 + k)
    before = coord.diagnostics()
    assert before["episodes_live"] >= 3 and before["slot0/live"] == before["episodes_live"]
    coord.persist()
    store.save(tmp_path)
    restored = SpyCoordinator(load_store(tmp_path), 1, seed=0, record=True, window=100)
    restored.restore()
    after = restored.diagnostics()
    for key in ("episodes_live", "episodes_dr", "episodes_dv", "slot0/live", "slot0/dr", "slot0/dv"):
        assert after[key] == before[key], key
