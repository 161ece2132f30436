"""The learner node's batching and de-duplication, without rclpy: which steps to hand to the learner, and when.

Each slot's source runs in lockstep: it publishes step ``t + 1`` only after it received the action for
step ``t``. The session collects complete steps (``offer``) and answers them in batches with
:meth:`ppod_ros.algo.learner.Learner.act`, one forward pass for all of them.

Batching rule. A slot is *awaited* when it was answered and its episode goes on: its next step comes
right away. A slot whose episode ended is not awaited (its next step comes after a reset, which may take
long), nor is a slot whose step the learner holds until the PPO update (it cannot send another before
the update answers it). The session acts as soon as every awaited slot has reported, else when the
flush timer, armed at the first step of a partial batch, fires ``ros.batch_wait`` seconds later
(``batch_wait <= 0``: act on every step at once). A slow or dead source then costs the others at most
``batch_wait`` per step.

Duplicates. A source re-publishes a step it got no answer to after ``ros.resend_timeout``: the answer
may have been lost on the way, or the step itself. A step already handed to the learner is therefore
answered again with the very action published for it (acting again would advance the learner's
per-slot state a second time, and the source may already have executed the first answer); a duplicate
of a step still held for the update is only counted, its answer comes with the update.

A lost source. The update runs once every slot has its ``num_steps`` rows, so a slot whose source
died (a sim machine that lost power) would hold it, and every other slot with it, forever.
:meth:`BatchSession.tick` lets the learner update without the slots that have sent nothing for
``update_timeout`` seconds while others are held (:meth:`ppod_ros.algo.learner.Learner.update_without`);
they rejoin with their next step. A slot never heard is late rather than lost (a sim machine still
starting, or a loaded one): it holds the update for up to ``unheard_timeout`` seconds from the
session's start, and is then left out like a silent one (a learner restarted while a sim machine
is down must not wait for it forever).

Silence. A learner that hears nothing at all holds nothing, so neither of the checks above sees it,
and its sources wait for answers to steps that never arrive (a transport that lost the learner
after a respawn, or no source running). :meth:`BatchSession.silent_news` reports such a silence
once, for the host to log with what it knows (which endpoints are matched).

Also: a step older than the slot's last one in the same episode is stale (a late re-publish) and
dropped; a second step for a slot that already has one waiting forces the earlier one to be answered
first, so a slot's steps reach the learner in order; a step the learner rejected does not count as
received, so the step the learner expects is still welcome (and is not taken for a duplicate). A
step counts as received only if the learner answered or holds *that* step: a new episode's start
sent to a slot that holds an earlier step is refused, and taking it as received would leave the
slot waiting for an answer that never comes (its re-sends taken for duplicates).

Time is passed in (``now``, monotonic seconds) so all of this is tested deterministically; the flush
timer itself lives in the node, behind :class:`BatchPort`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

from ppod_ros.core.protocol import ActionMsg, StepMsg

Key = tuple[int, int]


def _key(x) -> Key | None:
    """The step key of an answer (ActionMsg) or of a held entry (the step, or a tuple starting with it)."""
    if x is None:
        return None
    if isinstance(x, tuple):
        x = x[0]
    return getattr(x, "key", None)


class BatchLearner(Protocol):
    """What the session needs of :class:`ppod_ros.algo.learner.Learner`."""

    @property
    def held(self) -> Mapping[int, object]:
        """Slots whose step is held until after the update (answered by a later ``act``): the step
        (a :class:`StepMsg`, or a tuple whose first item is it)."""
        ...

    @property
    def done(self) -> bool: ...

    def act(self, msgs: dict[int, StepMsg]) -> dict[int, ActionMsg]:
        """Answers (a subset of) ``msgs`` and any held slots released by an update."""
        ...

    def update_without(self, quiet) -> dict[int, ActionMsg]:
        """Update now without the ``quiet`` slots if every slot not held is among them; answers the held."""
        ...


class BatchPort(Protocol):
    """What the session asks of its node."""

    def publish_action(self, slot: int, action: ActionMsg, resend: bool = False) -> None:
        """Publish ``action`` on the slot's action topic. ``resend``: the same object as last time for this
        slot (a duplicate's answer), so a node may publish the encoding it cached then."""
        ...

    def arm_flush(self) -> None:
        """Start the one-shot flush timer: call :meth:`BatchSession.flush` in ``batch_wait`` seconds."""
        ...

    def cancel_flush(self) -> None:
        """Stop the flush timer (a no-op when it is not running)."""
        ...


def silence_diagnosis(heard: int, answered: int, num_slots: int, replay_running: bool) -> str:
    """What a host adds to the :meth:`BatchSession.silent_news` warning: ``heard`` slots have a
    matched step publisher, ``answered`` a matched action subscriber, and whether a replay node is
    in the graph (it starts the episodes). Tells a source that is down from a transport that
    delivers nothing."""
    text = f"{heard}/{num_slots} slots have a step publisher, {answered}/{num_slots} an action subscriber"
    if heard == 0:
        return text + " (is a sim_node running, with the same slot_prefix and ROS_DOMAIN_ID?)"
    if not replay_running:
        return text + "; no replay_node in the graph, and it starts the episodes (is it running?)"
    return text + (
        ": matched, yet no step arrives (the transport lost this node: restart the sim and replay "
        "nodes; docs/ros.md, Troubleshooting)"
    )


class BatchSession:
    """Collects paired steps per slot, answers them in batches through ``learner``, publishes via ``out``."""

    def __init__(
        self,
        learner: BatchLearner,
        num_slots: int,
        batch_wait: float,
        out: BatchPort,
        now: float,
        *,
        update_timeout: float,
        unheard_timeout: float,
    ):
        """``now``: the session's start, for ``steps_per_s`` (and the throughput clock before the first step).
        ``update_timeout``: seconds of silence after which a slot heard before no longer holds the
        update (0: never, and no slot is ever left out). ``unheard_timeout``: seconds from ``now``
        for which a slot never heard holds it (0: for ever): a sim that starts late is waited for,
        not dropped from the first update (see :meth:`unheard`). Both are the node's
        ``ros.update_timeout`` and ``ros.unheard_timeout``: no default here, the config has one."""
        self.learner = learner
        self.num_slots = int(num_slots)
        self.batch_wait = float(batch_wait)
        self.update_timeout = float(update_timeout)
        self.unheard_timeout = float(unheard_timeout)
        self._heard: list[float | None] = [None] * self.num_slots  # when each slot last offered a step
        self._unheard_reported: list[int] = []  # unheard_news: the list last returned by unheard()
        self.out = out
        self.t0 = now
        self.t_first: float | None = None  # first step handed to the learner (throughput clock)
        self.steps_in = 0  # steps handed to the learner (rejected ones included)
        self.duplicates = 0
        self.stale = 0  # steps older than the slot's last one in the same episode (late re-sends), dropped
        self._ready: dict[int, StepMsg] = {}  # slot -> step waiting for the next act()
        self._last_in: list[Key | None] = [None] * self.num_slots  # key last handed to the learner
        self._last_out: list[ActionMsg | None] = [None] * self.num_slots  # action last published
        self._outstanding: set[int] = set()  # answered slots whose next step comes right away
        self._done_slots: set[int] = set()  # handed a step that ends its episode, not answered yet
        self._flush_deadline: float | None = None  # when the armed flush timer fires; None: not armed
        self._quiet_since = now  # last step offered (or last check with a step held): silent_news
        self._silence_reported = False

    # -- input ------------------------------------------------------------------------------------
    def offer(self, slot: int, step: StepMsg, now: float) -> None:
        """A complete step (observation and record paired) arrived for ``slot``."""
        if not 0 <= slot < self.num_slots:
            raise ValueError(f"slot {slot} outside 0..{self.num_slots - 1}")
        self._heard[slot] = now
        self._quiet_since = now
        self._silence_reported = False
        last = self._last_in[slot]
        if last == step.key:  # a re-published step: answer it again (if answered yet)
            self.duplicates += 1
            prev = self._last_out[slot]
            if prev is not None and prev.key == step.key:
                self.out.publish_action(slot, prev, resend=True)
            return
        if last is not None and step.episode == last[0] and step.t < last[1]:
            self.stale += 1
            return
        waiting = self._ready.get(slot)
        if waiting is not None:
            if waiting.key == step.key:
                return  # re-published before we acted on it: it is answered with the batch
            self._act(now)  # keep the slot's order: answer the earlier step first
        self._ready[slot] = step
        self._maybe_act(now)

    def flush(self, now: float) -> None:
        """The flush timer fired: answer whatever has reported."""
        self._flush_deadline = None
        self.out.cancel_flush()
        if self._ready:
            self._act(now)

    def tick(self, now: float) -> list[int]:
        """Called periodically: when slots are held for the update and every other slot has been
        silent for ``update_timeout`` s since it was last heard (or, never heard, for
        ``unheard_timeout`` s since the start), update without those; returns the slots left out."""
        held = self.learner.held
        if self.update_timeout <= 0 or not held:
            return []
        given_up = self.unheard_timeout > 0 and now - self.t0 >= self.unheard_timeout
        quiet = [
            k
            for k, heard in enumerate(self._heard)
            if k not in held and (given_up if heard is None else now - heard >= self.update_timeout)
        ]
        if len(quiet) + len(held) < self.num_slots:
            return []
        answers = self.learner.update_without(quiet)
        if not answers:
            return []
        for k in quiet:  # their next step is a new share; what they had awaited is void
            self._outstanding.discard(k)
        self._publish(answers)
        return quiet

    # -- queries ----------------------------------------------------------------------------------
    def unheard(self, now: float) -> list[int]:
        """Slots that hold the update although nothing has come from them since the session started
        ``update_timeout`` s or more ago (a sim not started yet, or one that is down): for the host
        to report. Empty while nothing is held, or with ``update_timeout`` 0."""
        if self.update_timeout <= 0 or not self.learner.held or now - self.t0 < self.update_timeout:
            return []
        return [k for k in range(self.num_slots) if self._heard[k] is None]

    def unheard_news(self, now: float) -> list[int]:
        """:meth:`unheard`, but only when it differs from the last call's (empty otherwise): what a
        host logs, once per change."""
        unheard = self.unheard(now)
        news = unheard if unheard and unheard != self._unheard_reported else []
        self._unheard_reported = unheard
        return news

    def silent_news(self, now: float, after: float) -> float | None:
        """The seconds for which no step has come from any slot, once per silence, when they first
        reach ``after`` (``None`` otherwise; ``after <= 0``: never). Time in which the learner holds
        a step does not count (the update, or the slots :meth:`tick` leaves out, keep the sources
        waiting then), so a host calling this every second or so times only true silence."""
        if after <= 0:
            return None
        if self.learner.held:
            self._quiet_since = now
            return None
        silent = now - self._quiet_since
        if silent < after or self._silence_reported:
            return None
        self._silence_reported = True
        return silent

    @property
    def flush_deadline(self) -> float | None:
        """When the armed flush timer is due (``None``: not armed); for hosts that poll instead of a timer."""
        return self._flush_deadline

    @property
    def ready_slots(self) -> frozenset[int]:
        """Slots with a step waiting for the next batch."""
        return frozenset(self._ready)

    @property
    def awaited_slots(self) -> frozenset[int]:
        """Slots the current batch waits for: answered, episode running, plus those already in."""
        return frozenset(self._outstanding | self._ready.keys())

    def last_action(self, slot: int) -> ActionMsg | None:
        return self._last_out[slot]

    def elapsed(self, now: float) -> float:
        """Seconds since the first step (since the start before any): the run's wall clock."""
        return now - (self.t_first if self.t_first is not None else self.t0)

    def stats(self, now: float) -> dict[str, float]:
        return {
            "steps_in": self.steps_in,
            "duplicates": self.duplicates,
            "stale": self.stale,
            "steps_per_s": self.steps_in / max(now - self.t0, 1e-9),
            "held_slots": len(self.learner.held),
        }

    # -- acting -----------------------------------------------------------------------------------
    def _maybe_act(self, now: float) -> None:
        """Answer now if every slot we wait for has reported, else within ``batch_wait``."""
        if not self._ready:
            return
        if self.batch_wait <= 0 or len(self._ready) >= len(self._outstanding | self._ready.keys()):
            self._flush_deadline = None
            self.out.cancel_flush()
            self._act(now)
        elif self._flush_deadline is None:
            # armed once per partial batch: later steps of the batch do not push the deadline back
            self._flush_deadline = now + self.batch_wait
            self.out.arm_flush()

    def _act(self, now: float) -> None:
        msgs, self._ready = self._ready, {}
        if self.t_first is None:
            self.t_first = now
        previous = {k: self._last_in[k] for k in msgs}
        for k, m in msgs.items():
            self._last_in[k] = m.key
            self._outstanding.discard(k)
            if m.done:
                self._done_slots.add(k)
        self.steps_in += len(msgs)
        answers = self.learner.act(msgs)
        held = self.learner.held
        for k, m in msgs.items():
            if not (_key(answers.get(k)) == m.key or _key(held.get(k)) == m.key):
                # rejected by the learner (e.g. does not follow the slot's pending step, or the slot
                # holds an earlier step for the update, whose answer may even be among ``answers``):
                # it does not count as received, so the step it expects is still welcome
                self._last_in[k] = previous[k]
                self._done_slots.discard(k)
        self._publish(answers)  # may include held slots released by an update
        if self.update_timeout > 0 and held:  # the others lost long ago: no need to wait for the timer
            self.tick(now)

    def _publish(self, answers: dict[int, ActionMsg]) -> None:
        for k, a in answers.items():
            self.out.publish_action(k, a)
            self._last_out[k] = a
            if k in self._done_slots:
                self._done_slots.discard(k)
            else:
                self._outstanding.add(k)  # its next step comes right away (not after a reset)
