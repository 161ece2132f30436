"""The replay node's per-slot episode state machine, without rclpy: :class:`ReplaySession`.

For every env slot the session asks the coordinator for each new episode's source, starts a live
episode through the simulator's reset service or serves a recorded one itself (lockstep, recorded
action, log-prob 0), feeds the step/action stream to the coordinator, and watches the slot's
liveness. The node only decodes messages, calls the session, and carries out what the session asks
through its output port (:class:`ReplayPort`). Time is always an argument (``now``, monotonic
seconds): nothing here reads a clock, so every transition is unit-tested deterministically.

States of one slot and why each transition exists::

      idle ── tick, learner present ──► next_source(slot) ◄─────────────────────────┐
        ▲                                 │ live          │ dr / dv                  │
        │                                 ▼               ▼                          │
        │              ┌────────────► waiting_sim       replay ◄──┐ answer to the    │
        │  not ready   │               │  ▲  │            │  │  └──┘ served step:    │
        │  (each tick) └───────────────┘  │  │ request    │  │      serve the next   │
        │                                 │  │ sent       │  └─ answer to the last ──┤
        │       !ok / no uid / no answer  │  ▼            │     step                 │
        │       within reset_timeout    resetting         │                          │
        │                                 │ ok: uid       │                          │
        │                                 ▼               │                          │
        │                               live ── answer to the done step ─────────────┘
        │                                 │               │
        └─────────── source lost ◄────────┴───────────────┘
             live: nothing heard for lost_timeout or no progress for slot_timeout;
             replay: the served step unanswered for slot_timeout

* ``idle`` -> start: no episode starts before the learner's action publishers are there, else the
  first steps of every slot go unanswered and the sources time out at once;
* ``waiting_sim`` -> ``resetting``: the simulator's reset service may not be up yet (or restarting),
  so the request is retried on every tick instead of failing the slot;
* ``resetting`` -> ``waiting_sim``: a failed or malformed answer, or none in time (a lost request
  or answer, or a dead simulator), is cancelled and retried rather than blocking the slot. The
  time allowed starts at ``FIRST_RESET_TIMEOUT`` and doubles with each unanswered try up to
  ``reset_timeout``: an answer is lost whenever the server has not yet matched a new client's
  response reader ("failed to send response (timeout)" in the simulator's log), which is the rule
  right after either side (re)started, so a short first wait is what keeps restarts quick, while
  the doubling keeps a slow but healthy simulator from being asked again and again. A refusal
  (``ok`` false, or no uid) is asked again after a wait that doubles the same way with each
  refusal in a row (a simulator whose every reset fails is not asked ten times a second), and its
  warnings are throttled;
* ``resetting`` -> ``live``: the answer carries the episode uid; steps and answers that overtook it
  (different writers, different topics) were stashed and are replayed in ``t`` order;
* ``live`` -> next: the learner's answer to the terminal step carries ``V(s_T)``, so only that
  answer (not the terminal step) ends the episode;
* ``live``/``resetting``/``waiting_sim`` -> next: a *restarted* simulator (a new publisher on the
  slot's step topic, :meth:`ReplaySession.on_source_restarted`) will never continue the episode it
  had; the partial episode is dropped at once instead of after ``lost_timeout``, and the reset
  is asked of the new simulator at once, its wait back at ``FIRST_RESET_TIMEOUT``;
* ``live``/``replay`` -> lost: a source that stops (no step, not even a re-published one, for
  ``lost_timeout``; no progress for ``slot_timeout``) would hold its slot forever; the partial
  episode is dropped (:meth:`Coordinator.source_lost`) and the slot starts over;
* ``replay`` -> ``replay``: the session is the source, one recorded step per answer, and it
  re-publishes its unanswered step every ``resend_timeout`` like the simulator does (a step lost on
  the wire would otherwise stall the slot until ``slot_timeout``).

``idle`` is transient after the start: a finished or lost episode goes straight to the next source.

Stream rules (why, in a line each):

* a live step with ``t`` not above the last one is the source re-publishing its unanswered step: it
  proves the source alive (heartbeat) but is no progress, so a stuck slot still hits ``slot_timeout``;
* a live episode is recorded only from ``t == 0`` (a first step with a later ``t`` is rejected for
  the recorder, and the episode followed without recording: see below);
* an answer for a step not seen yet overtook it and is consumed when its step comes; an answer to
  an earlier step still records that step's value. The replay node records passively and can lag
  far behind the lockstep loop, with one topic's backlog ahead of another's, so up to
  ``answer_stash_limit`` answers are kept per slot and, beyond, the *oldest* is dropped (that
  step's value is then unknown): the newest may be the answer to the episode's last step, and
  without it the slot would wait for ``slot_timeout`` (measured: 60 s stalls of every update on
  sparse LunarLander with 64-step rollouts, when the newest was dropped);
* a live episode whose first steps were missed (more steps came before the reset answer than the
  stash keeps) cannot be recorded, but it is followed to its end all the same (``unrecorded``):
  dropped as a lost episode when the answer to its last step comes, not after ``slot_timeout``;
* steps arriving while the reset answer is on its way are kept (the last ``stash_limit``) and
  replayed in ``t`` order once the uid is known; a stashed answer that ends the episode stops
  that replay (the node before this session fed the remaining stashed steps to the next episode);
* a repeated answer (the learner re-sends until the next step comes) is ignored, and so is an
  answer for an episode that is over or was never served on the slot (counted:
  ``answers_other_episode``), a step of an episode the slot is not running (``steps_other_episode``:
  an old episode's re-send, or a source nobody scheduled), and an overtaking answer beyond the
  stash (``answers_stash_full``);
* the node's own replayed steps come back on its subscriptions: :meth:`ReplaySession.is_own` lets
  it drop them by key before decoding.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from ppod_ros.core.protocol import ActionMsg, StepMsg

if TYPE_CHECKING:
    from ppod_ros.core.episode import Episode

RESET_TIMEOUT = 5.0  # s without an answer from the reset service before the request is retried (at most)
UPDATE_LIMIT = 10  # slot time-outs a learner's update may last before its slots are abandoned anyway
# the learner says 'updating' every UPDATING_HEARTBEAT s through an update; unsaid for
# UPDATING_STALE s, the update is over (the learner died in it)
UPDATING_HEARTBEAT, UPDATING_STALE = 1.0, 5.0
FIRST_RESET_TIMEOUT = 0.5  # the same for a slot's first try; doubled on each unanswered try up to RESET_TIMEOUT
WARN_INTERVAL = 10.0  # seconds between two warnings of one kind (the rest are counted)
MIN_SAVE_INTERVAL = 10.0  # s between two saves triggered by episode counts (a save writes bags)
STASH_LIMIT = 64  # steps kept per slot while the reset answer is on its way (they carry observations)
ANSWER_STASH_LIMIT = 256  # answers kept per slot that overtook their step (small: a key and a few numbers)
LEARNER_WAIT_LOG_AFTER = 10.0  # s of waiting for the learner before saying so (once)

STATES = ("idle", "waiting_sim", "resetting", "live", "replay")


# -- what the session needs from its surroundings ----------------------------------------------
class ReplayPort(Protocol):
    """What the session asks of its node (the node implements it on rclpy; the tests fake it)."""

    def publish_step(self, slot: int, step: StepMsg) -> None:
        """Serve a replayed step on the slot's observation and step topics; also called, with the
        very same ``step``, for re-sends (the node may re-use the last encoding of that key)."""

    def request_reset(self, slot: int) -> bool:
        """Ask the slot's simulator to start an episode; ``False`` if its service is not ready
        (the session stays in ``waiting_sim`` and asks again on the next tick). The answer comes
        back through :meth:`ReplaySession.on_reset_answer`, possibly from within this call."""

    def cancel_reset(self, slot: int) -> None:
        """Drop the slot's pending reset request: its answer, should it still come, must not be
        delivered (the next request of the slot may be pending by then)."""

    def clear_pending(self, slot: int) -> None:
        """Forget the slot's half-paired messages: a lost source's halves never find a partner."""

    def reject(self, kind: str, detail: str) -> None:
        """Malformed or unexpected input, dropped (the node logs the first of each kind, counts the rest)."""

    def log(self, level: str, text: str) -> None:
        """``level``: ``'info'``, ``'warning'`` or ``'error'``."""


class SourceDecision(Protocol):
    """One episode's source, as :meth:`Coordinator.next_source` decides it."""

    @property
    def kind(self) -> str: ...  # 'live' | 'dr' | 'dv'

    @property
    def episode(self) -> Episode | None: ...  # the recorded episode for 'dr' / 'dv'


class CoordinatorLike(Protocol):
    """The part of :class:`ppod_ros.algo.sources.Coordinator` the session drives."""

    @property
    def live_episodes(self) -> int: ...

    def next_source(self, slot: int) -> SourceDecision: ...

    def observe_step(self, slot: int, msg: StepMsg) -> None: ...

    def observe_action(self, slot: int, msg: ActionMsg) -> object: ...

    def episode_finished(self, slot: int) -> None: ...

    def source_lost(self, slot: int) -> None: ...


class ReplayServer(Protocol):
    """Serves one recorded episode (:class:`ppod_ros.algo.sources.ReplaySlot`)."""

    @property
    def uid(self) -> int: ...

    @property
    def done(self) -> bool: ...

    def start(self) -> StepMsg: ...

    def step(self, msg: ActionMsg) -> StepMsg: ...


def _replay_slot(episode: Episode) -> ReplayServer:
    # Imported late: core must not depend on algo at import time.
    from ppod_ros.algo.sources import ReplaySlot

    return ReplaySlot(episode)


# -- the save policy ------------------------------------------------------------------------------
class SavePolicy:
    """When the store is saved: every ``every_episodes`` live episodes but at most every
    ``min_interval`` s (saving writes bags; a burst of short episodes must not save back to back),
    and every ``every_s`` s (so a run of replays or failures still persists its schedule and values).
    ``0`` disables either trigger."""

    def __init__(
        self, every_episodes: int = 0, every_s: float = 0.0, min_interval: float = MIN_SAVE_INTERVAL, now: float = 0.0
    ):
        self.every_episodes = int(every_episodes)
        self.every_s = float(every_s)
        self.min_interval = float(min_interval)
        self.saved_at = float(now)  # the start counts as a save: nothing new to write yet
        self.saved_at_episodes = 0

    def episodes_due(self, live_episodes: int, now: float) -> bool:
        """The episode trigger, evaluated when an episode ends."""
        return (
            self.every_episodes > 0
            and live_episodes - self.saved_at_episodes >= self.every_episodes
            and now - self.saved_at >= self.min_interval
        )

    def time_due(self, now: float) -> bool:
        """The periodic trigger, evaluated on every tick."""
        return self.every_s > 0 and now - self.saved_at > self.every_s

    def mark_saved(self, live_episodes: int, now: float) -> None:
        self.saved_at_episodes = int(live_episodes)
        self.saved_at = float(now)


# -- the session ---------------------------------------------------------------------------------
@dataclass
class _Slot:
    index: int
    state: str = "idle"
    uid: int | None = None  # the episode running (None while the reset answer is on its way)
    replay: ReplayServer | None = None  # while state == 'replay'
    source: str = ""  # the running episode's source, 'live' | 'dr' | 'dv' (for /diagnostics; '' before the first)
    last_step: tuple[int, int] | None = None  # last new step key observed / served
    last_step_done: bool = False
    last_action: tuple[int, int] | None = None  # last answer consumed
    stash_steps: list[StepMsg] = field(default_factory=list)  # steps seen while the reset answer is on its way
    stash_actions: dict[tuple[int, int], ActionMsg] = field(default_factory=dict)  # answers that overtook their step
    unrecorded: bool = False  # the live episode's start was missed: followed to its end, not recorded
    since: float = 0.0  # time of entering the current state
    last_heard: float = 0.0
    last_progress: float = 0.0
    last_pub: StepMsg | None = None  # the replayed step served last (re-sent until answered)
    last_pub_time: float = 0.0
    reset_tries: int = 0  # consecutive reset requests without an answer (their time-out doubles)
    reset_refusals: int = 0  # consecutive resets the simulator refused (the wait before the next doubles)
    retry_at: float = 0.0  # no reset is asked before this (after a refusal)


class ReplaySession:
    """All slots of the replay node: which source each runs, and the liveness of each.

    ``lost_timeout``: s without any step of a live episode (re-published ones count) before its
    source is declared lost; only with ``resend_timeout > 0``, because only then do sources
    re-publish (heartbeat) while they wait. ``slot_timeout``: s without progress (a new step or a
    consumed answer) before a live or replayed episode is abandoned; ``<= 0`` disables it.
    ``resend_timeout``: s before the unanswered replayed step is re-published; ``<= 0`` never.
    ``replay_factory`` builds the server of a recorded episode (default:
    :class:`ppod_ros.algo.sources.ReplaySlot`). ``now``: the session's start (monotonic s).
    """

    def __init__(
        self,
        num_slots: int,
        coordinator: CoordinatorLike,
        out: ReplayPort,
        *,
        lost_timeout: float,
        slot_timeout: float,
        resend_timeout: float,
        reset_timeout: float = RESET_TIMEOUT,
        save_every_episodes: int = 0,
        save_every_s: float = 0.0,
        min_save_interval: float = MIN_SAVE_INTERVAL,
        stash_limit: int = STASH_LIMIT,
        answer_stash_limit: int = ANSWER_STASH_LIMIT,
        learner_wait_log_after: float = LEARNER_WAIT_LOG_AFTER,
        replay_factory: Callable[[Episode], ReplayServer] | None = None,
        now: float = 0.0,
    ):
        if num_slots < 1:
            raise ValueError(f"num_slots must be >= 1 (got {num_slots})")
        self.num_slots = int(num_slots)
        self.coord = coordinator
        self.out = out
        self.resend_timeout = float(resend_timeout)
        # Sources re-send an unanswered step every resend_timeout, so silence means a dead source;
        # lost_timeout leaves room for PPO updates and a busy machine.
        self.heartbeat_timeout = float(lost_timeout) if self.resend_timeout > 0 else float("inf")
        self.slot_timeout = float(slot_timeout) if float(slot_timeout) > 0 else float("inf")
        self.reset_timeout = float(reset_timeout)
        self.stash_limit = int(stash_limit)
        self.answer_stash_limit = int(answer_stash_limit)
        self.learner_wait_log_after = float(learner_wait_log_after)
        self.replay_factory = replay_factory or _replay_slot
        self.save_policy = SavePolicy(save_every_episodes, save_every_s, min_save_interval, now=now)
        self.save_policy.saved_at_episodes = coordinator.live_episodes  # a restored count is not all new
        self.counts: Counter[str] = Counter()
        self._warned: dict[str, tuple[float, int]] = {}  # kind -> (time of the last warning, suppressed since)
        self._slots = [_Slot(k) for k in range(self.num_slots)]
        self._t0 = float(now)
        self._learner_seen = False
        self._updating_since: float | None = None  # the learner said it is in an update (learner_updating)
        self._updating_heard = 0.0  # when it last said so
        self._waiting_logged = False
        self._save_requested = False

    # -- queries ----------------------------------------------------------------------------
    def state(self, slot: int) -> str:
        return self._slots[slot].state

    def uid(self, slot: int) -> int | None:
        """The slot's running episode (``None`` before the reset answer)."""
        return self._slots[slot].uid

    def last_step(self, slot: int) -> tuple[int, int] | None:
        """Key of the last new step observed (live) or served (replay) on the slot."""
        return self._slots[slot].last_step

    def is_own(self, slot: int, episode_uid: int) -> bool:
        """A message of ``episode_uid`` on the slot's topics is one this node published itself (a
        replayed step coming back to its own subscription): the node drops it before decoding."""
        s = self._slots[slot]
        return s.state == "replay" and s.uid == episode_uid

    @property
    def learner_seen(self) -> bool:
        return self._learner_seen

    def stats(self) -> dict[str, int | str]:
        """Per slot ``slot<k>/state``, ``slot<k>/source`` (``live`` / ``dr`` / ``dv``), ``slot<k>/episode``
        (the uid, ``''`` while unknown) and ``slot<k>/t`` (the last step observed or served, -1 before
        one), then the session's counters (``session/<name>``), for /diagnostics (``ppod view``'s badges)."""
        d: dict[str, int | str] = {}
        for s in self._slots:
            d[f"slot{s.index}/state"] = s.state
            d[f"slot{s.index}/source"] = s.source
            d[f"slot{s.index}/episode"] = "" if s.uid is None else s.uid
            d[f"slot{s.index}/t"] = -1 if s.last_step is None else s.last_step[1]
        d.update({f"session/{k}": int(v) for k, v in sorted(self.counts.items())})
        return d

    # -- inputs ------------------------------------------------------------------------------
    def learner_present(self, present: bool = True) -> None:
        """The learner's action publishers are there (the node checks while :attr:`learner_seen` is
        False; any action message also counts). Latched: a learner that goes away later is caught
        by the slot timeouts, not by stopping the schedule."""
        if present:
            self._learner_seen = True

    def learner_updating(self, updating: bool, now: float) -> None:
        """The learner says it is in a PPO update (``True``: at its start and every
        ``UPDATING_HEARTBEAT`` s through it) or not (``False``: its statuses between updates). Its
        single thread answers no slot meanwhile, which may take longer than ``slot_timeout`` (a full
        arena's update on a busy machine). The update's time does not count against a slot whose
        answer the learner owes: its no-progress clock is paused, not restarted, so a slot the
        learner never answers still ends ``slot_timeout`` of its own time later. An update not said
        again for ``UPDATING_STALE`` s is over at its last word (a learner that died in it); past
        ``UPDATE_LIMIT`` slot time-outs of update the slots it owes are abandoned as before."""
        if updating:
            if self._updating_since is None:
                self._updating_since = now
            self._updating_heard = now
        else:  # (a respawned learner's first word ends a dead one's update at most a beat after its last)
            self._end_update(min(now, self._updating_heard + UPDATING_HEARTBEAT))

    def _end_update(self, end: float) -> None:
        since = self._updating_since
        if since is None:
            return
        self._updating_since = None
        end = min(end, since + UPDATE_LIMIT * self.slot_timeout)
        for s in self._slots:
            if self._learner_owes(s):
                s.last_progress += max(0.0, end - max(since, s.last_progress))

    def _learner_owes(self, s: _Slot) -> bool:
        """The slot's step was served or observed and the learner has not answered it."""
        return s.state in ("live", "replay") and s.last_step is not None and s.last_action != s.last_step

    def _learner_in_update(self, now: float) -> bool:
        return self._updating_since is not None and now - self._updating_since <= UPDATE_LIMIT * self.slot_timeout

    def on_step(self, slot: int, step: StepMsg, now: float) -> None:
        """A complete (paired, decoded) step from the slot's topics, not one of our own (:meth:`is_own`)."""
        s = self._slots[slot]
        if s.state == "resetting":
            s.stash_steps.append(step)
            del s.stash_steps[: -self.stash_limit]
            self.counts["steps_stashed"] += 1
            return
        if s.state == "live" and step.episode == s.uid:
            self._live_step(s, step, now)
        else:  # an old episode's re-published step, or a source not scheduled here
            self.counts["steps_other_episode"] += 1

    def on_action(self, slot: int, action: ActionMsg, now: float) -> None:
        """The learner's answer on the slot's action topic (any answer proves the learner is there)."""
        s = self._slots[slot]
        self._learner_seen = True
        a = action
        if a.episode != s.uid and s.state != "resetting":
            self.counts["answers_other_episode"] += 1  # an episode that is over (a re-send), or a bad uid
            return
        if s.state == "resetting" or (s.state == "live" and (s.last_step is None or a.t > s.last_step[1])):
            if a.key not in s.stash_actions and len(s.stash_actions) >= self.answer_stash_limit:
                del s.stash_actions[min(s.stash_actions, key=lambda k: k[1])]  # the oldest: see the module doc
                self.counts["answers_stash_full"] += 1
            s.stash_actions[a.key] = a  # overtook its step (or the reset answer)
            self.counts["actions_stashed"] += 1
            return
        if s.state == "live":
            self._live_action(s, a, now)
        elif s.state == "replay":
            self._replay_action(s, a, now)

    def on_reset_answer(self, slot: int, ok: bool, message: str, now: float) -> None:
        """The reset service answered: ``ok`` with the new episode's uid as ``message``, or not
        (``message`` says why). Answers of cancelled requests must not reach here (see
        :meth:`ReplayPort.cancel_reset`); any answer outside ``resetting`` is ignored."""
        s = self._slots[slot]
        if s.state != "resetting":
            return  # cancelled (timed out) meanwhile
        s.reset_tries = 0
        if not ok:
            self._refused(s, f"the simulator could not start an episode: {message}", now)
            return
        try:
            uid = int(message)
        except ValueError:
            self._refused(s, f"reset answered '{message}', not an episode uid", now)
            return
        s.reset_refusals = 0
        s.uid = uid
        s.state = "live"
        s.since = s.last_heard = s.last_progress = now
        stashed, s.stash_steps = s.stash_steps, []
        for step in sorted((m for m in stashed if m.episode == uid), key=lambda m: m.t):
            if s.state != "live" or s.uid != uid:
                break  # a stashed answer ended the episode: the rest belongs to no running episode
            self._live_step(s, step, now)

    def on_source_restarted(self, slot: int, now: float) -> None:
        """A new simulator process serves the slot (the node saw a new publisher on its step topic).

        Whatever the slot's live episode was, its source is gone: the partial episode is dropped now
        (not after ``lost_timeout``) and a new one is asked of the new simulator at once, with the
        first try's short time-out. A replayed episode goes on: it does not involve the simulator."""
        s = self._slots[slot]
        s.reset_tries = s.reset_refusals = 0
        s.retry_at = now  # a new simulator: no wait left over from the old one's refusals
        self.counts["source_restarts"] += 1
        if s.state in ("resetting", "waiting_sim"):
            if s.state == "resetting":
                self.out.cancel_reset(slot)
            self._try_reset(s, now)
        elif s.state == "live":
            self._warn_throttled(
                "restarted",
                f"slot {slot}: a restarted simulator serves the slot; episode {s.uid} (at {s.last_step}) is dropped",
                now,
            )
            self._lost(s, now)

    def tick(self, now: float) -> None:
        """Periodic (the node: every 0.1 s): start slots, retry resets, check liveness, re-send."""
        if not self._learner_seen:
            # Start no episode before the learner's action publishers are there.
            if now - self._t0 > self.learner_wait_log_after and not self._waiting_logged:
                self._waiting_logged = True
                self.out.log("info", "waiting for the learner (no publisher on the action topics yet)")
            return
        if self._updating_since is not None and now - self._updating_heard > UPDATING_STALE:
            self._end_update(self._updating_heard)  # the learner stopped saying so: it died in the update
        for s in self._slots:
            if s.state == "idle":
                self._begin(s, now)
            elif s.state == "waiting_sim":
                if now >= s.retry_at:
                    self._try_reset(s, now)
            elif s.state == "resetting":
                timeout = min(self.reset_timeout, FIRST_RESET_TIMEOUT * 2 ** min(s.reset_tries, 16))
                if now - s.since > timeout:
                    s.reset_tries += 1
                    self.out.cancel_reset(s.index)
                    s.state = "waiting_sim"  # retried on the next tick
                    self.counts["reset_timeouts"] += 1
                    self._warn_throttled(
                        "reset_timeout",
                        f"slot {s.index}: no answer from the reset service in {timeout:.1f} s, retrying",
                        now,
                    )
            elif s.state == "live":
                # Silence counts against the source only while the source owes the next step: while
                # the learner owes the answer (a long PPO update, a busy machine) the source has
                # nothing to say but re-sends, and those may queue behind the update. No progress at
                # all for slot_timeout still ends the episode (a restarted learner never answers).
                learner_owes = self._learner_owes(s)
                silent, stuck = now - s.last_heard, now - s.last_progress
                stuck_counts = not (learner_owes and self._learner_in_update(now))  # see learner_updating
                if (silent > self.heartbeat_timeout and not learner_owes) or (
                    stuck > self.slot_timeout and stuck_counts
                ):
                    why = (
                        f"no progress for {stuck:.1f} s"
                        if stuck > self.slot_timeout
                        else f"nothing heard for {silent:.1f} s"
                    )
                    self._warn_throttled(
                        "lost",
                        f"slot {s.index}: source lost mid-episode {s.uid} at {s.last_step} ({why}); "
                        "the partial episode is dropped",
                        now,
                    )
                    self._lost(s, now)
            elif s.state == "replay":
                if now - s.last_progress > self.slot_timeout and not (
                    self._learner_owes(s) and self._learner_in_update(now)
                ):
                    self.out.log(
                        "warning",
                        f"slot {s.index}: replayed episode {s.uid} got no answer for "
                        f"{now - s.last_progress:.1f} s; abandoned",
                    )
                    self._lost(s, now)
                elif self.resend_timeout > 0 and s.last_pub is not None and now - s.last_pub_time > self.resend_timeout:
                    self.out.publish_step(s.index, s.last_pub)
                    s.last_pub_time = now
                    self.counts["resends"] += 1

    # -- saving ------------------------------------------------------------------------------
    def save_due(self, now: float) -> bool:
        """Whether the node should save the store now (then :meth:`mark_saved`). The episode trigger
        is decided when an episode ends and held until the save; the periodic one on each call
        (the node: after :meth:`tick`), and only once the learner is there (nothing changes before)."""
        return self._save_requested or (self._learner_seen and self.save_policy.time_due(now))

    def mark_saved(self, now: float) -> None:
        """The node saved (or started a background save, or skipped one because the previous is
        still writing: the next trigger saves again)."""
        self._save_requested = False
        self.save_policy.mark_saved(self.coord.live_episodes, now)

    # -- transitions -------------------------------------------------------------------------
    def _begin(self, s: _Slot, now: float) -> None:
        d = self.coord.next_source(s.index)
        s.source = d.kind
        s.last_step = s.last_action = None
        s.last_step_done = False
        s.stash_steps, s.stash_actions = [], {}
        s.unrecorded = False
        s.last_pub = None
        s.since = s.last_progress = s.last_heard = now
        if d.kind == "live":
            s.state, s.uid, s.replay = "waiting_sim", None, None
            self._try_reset(s, now)
            return
        if d.episode is None:
            raise ValueError(f"slot {s.index}: the coordinator chose '{d.kind}' without an episode")
        r = self.replay_factory(d.episode)
        s.replay, s.uid, s.state = r, r.uid, "replay"
        step = r.start()
        self.coord.observe_step(s.index, step)
        self._serve(s, step, now)

    def _refused(self, s: _Slot, why: str, now: float) -> None:
        """The simulator answered the reset without an episode: asked again after a wait that doubles
        with each refusal in a row, up to ``reset_timeout`` (a simulator whose every reset fails
        must not be asked ten times a second, nor flood the log)."""
        self.counts["reset_failures"] += 1
        wait = min(self.reset_timeout, FIRST_RESET_TIMEOUT * 2 ** min(s.reset_refusals, 16))
        s.reset_refusals += 1
        s.state, s.since, s.retry_at = "waiting_sim", now, now + wait
        self._warn_throttled("reset_refused", f"slot {s.index}: {why}; asked again in {wait:.1f} s", now)

    def _try_reset(self, s: _Slot, now: float) -> None:
        # State first: the port may answer from within request_reset.
        s.state, s.since = "resetting", now
        if self.out.request_reset(s.index):
            self.counts["resets"] += 1
        elif s.state == "resetting":
            s.state = "waiting_sim"  # retried by the tick once the simulator is there

    def _serve(self, s: _Slot, step: StepMsg, now: float) -> None:
        self.out.publish_step(s.index, step)
        s.last_pub, s.last_pub_time = step, now
        s.last_step = step.key
        s.last_step_done = step.done

    def _live_step(self, s: _Slot, step: StepMsg, now: float) -> None:
        s.last_heard = now
        if s.last_step is not None and step.t <= s.last_step[1]:
            self.counts["heartbeats"] += 1
            return  # re-published (the source's heartbeat), not progress
        if s.last_step is None and step.t != 0:
            self.out.reject("not_pending", f"slot {s.index}: live episode {s.uid} began with t = {step.t}")
            s.unrecorded = True  # followed to its end (see the module doc)
        if not s.unrecorded:
            self.coord.observe_step(s.index, step)
        s.last_step = step.key
        s.last_step_done = step.done
        s.last_progress = now
        a = s.stash_actions.pop(step.key, None)
        if a is not None:
            self._live_action(s, a, now)

    def _live_action(self, s: _Slot, a: ActionMsg, now: float) -> None:
        if a.key == s.last_action:
            return  # a duplicate
        if a.key != s.last_step:
            # Overtaken by the next step (the sim and the learner are different writers): the
            # value of the earlier step still goes into the record.
            if not s.unrecorded:
                self.coord.observe_action(s.index, a)
            return
        s.last_action = a.key
        s.last_progress = s.last_heard = now  # the source owes the next step from now on
        if s.unrecorded:
            if s.last_step_done:
                self.counts["unrecorded"] += 1
                self._lost(s, now)
            return
        self.coord.observe_action(s.index, a)
        if s.last_step_done:
            self._episode_over(s, now)

    def _replay_action(self, s: _Slot, a: ActionMsg, now: float) -> None:
        r = s.replay
        if r is None or a.key != s.last_step or a.key == s.last_action:
            return  # a duplicate or an answer to an earlier step
        s.last_action = a.key
        s.last_progress = s.last_heard = now
        self.coord.observe_action(s.index, a)
        if r.done:
            self._episode_over(s, now)
            return
        step = r.step(a)
        self.coord.observe_step(s.index, step)
        self._serve(s, step, now)

    def _warn_throttled(self, kind: str, text: str, now: float) -> None:
        """At most one warning of ``kind`` per ``WARN_INTERVAL`` s; the others are counted and
        summed up in the next one (a busy machine must not turn the log into a flood)."""
        last, quiet = self._warned.get(kind, (-math.inf, 0))
        if now - last < WARN_INTERVAL:
            self._warned[kind] = (last, quiet + 1)
            return
        more = f" ({quiet} more like it in the last {now - last:.0f} s)" if quiet else ""
        self.out.log("warning", text + more)
        self._warned[kind] = (now, 0)

    def _episode_over(self, s: _Slot, now: float) -> None:
        self.coord.episode_finished(s.index)
        if self.save_policy.episodes_due(self.coord.live_episodes, now):
            self._save_requested = True
        self._begin(s, now)

    def _lost(self, s: _Slot, now: float) -> None:
        self.coord.source_lost(s.index)
        self.out.clear_pending(s.index)
        self.counts["lost"] += 1
        s.state = "idle"
        self._begin(s, now)
