"""The three nodes' sessions wired together in one process, without DDS: a message bus with virtual time.

SimSession, ReplaySession (with the real Coordinator and ReplayStore) and BatchSession (with the
real Learner) talk through :class:`VirtualStack`, which delivers every message in order after
``latency`` s of virtual time and runs the nodes' timers (the replay node's tick, the sim's
re-sends, the learner's flush timer) as the nodes do. What the protocol does over many episodes
and updates can then be checked quickly and deterministically, e.g. that no slot waits for a
time-out in normal operation.
"""

from __future__ import annotations

import heapq
import itertools
from collections import Counter

from ppod_ros.algo.sources import LiveSlot
from ppod_ros.core.config import Config
from ppod_ros.core.sessions.learner_batch import BatchSession
from ppod_ros.core.sessions.replay_slots import ReplaySession
from ppod_ros.core.sessions.sim_slots import SimSession
from ppod_ros.experiment import build


class VirtualStack:
    """``update_s``: virtual seconds a PPO update keeps the learner busy (messages to it wait, the
    other nodes go on, as on DDS with a deep queue)."""

    def __init__(self, cfg: Config, latency: float = 0.0005, tick: float = 0.1, update_s: float = 0.0):
        self.cfg, self.latency, self.tick_period, self.update_s = cfg, latency, tick, update_s
        self.learner_busy_until = 0.0
        self.now = 0.0
        self._q: list = []
        self._seq = itertools.count()
        self.logs: list[tuple[str, str, str]] = []  # (node, level, text)
        self.rejected: Counter[str] = Counter()
        exp = self.exp = build(cfg, log=lambda text: None)
        n, ros = cfg.num_envs, cfg.ros
        lives = {k: LiveSlot(exp.env(), seed=cfg.seed * 1000 + k) for k in range(n)}
        self.sim = SimSession(lives, _SimPort(self), resend_timeout=ros.resend_timeout)
        self.store = exp.store()
        self.coord = exp.coordinator(self.store, n)
        self.replay = ReplaySession(
            n,
            self.coord,
            _ReplayPort(self),
            lost_timeout=ros.lost_timeout,
            slot_timeout=ros.slot_timeout,
            resend_timeout=ros.resend_timeout,
            now=0.0,
        )
        self.learner = exp.learner(n, logger=lambda text: self.logs.append(("learner", "warning", text)))
        self.batch = BatchSession(
            self.learner,
            n,
            ros.batch_wait,
            _BatchPort(self),
            now=0.0,
            update_timeout=ros.update_timeout,  # inert: the bus never ticks (no slot falls silent here)
            unheard_timeout=ros.unheard_timeout,
        )
        self._flush_at: float | None = None
        self._pending_reset: dict[int, int] = {}
        self._next_tick = 0.0
        self._next_resend = 0.0
        self.replay.learner_present()

    # -- the bus -------------------------------------------------------------------------------
    def send(self, kind: str, slot: int, payload) -> None:
        heapq.heappush(self._q, (self.now + self.latency, next(self._seq), kind, slot, payload))

    def _deliver(self, kind: str, slot: int, payload) -> None:
        if kind == "step_from_sim" or kind == "step_from_replay":
            self.send("step_to_learner", slot, payload)
            if kind == "step_from_sim":  # the replay node drops its own steps (is_own)
                self.replay.on_step(slot, payload, self.now)
        elif kind == "step_to_learner":
            if self.now < self.learner_busy_until:  # in the update: it waits in the queue, in order
                heapq.heappush(self._q, (self.learner_busy_until, next(self._seq), kind, slot, payload))
                return
            updates = self.learner.updates
            self.batch.offer(slot, payload, self.now)
            if self.learner.updates > updates:
                self.learner_busy_until = self.now + self.update_s
        elif kind == "action":
            self.sim.on_action(slot, payload, self.now)
            self.replay.on_action(slot, payload, self.now)
        elif kind == "reset":
            ok, msg = self.sim.on_reset(slot, self.now)
            self.send("reset_answer", slot, (payload, ok, msg))
        elif kind == "reset_answer":
            req, ok, msg = payload
            if self._pending_reset.get(slot) == req:  # ResetClients drops answers of cancelled requests
                del self._pending_reset[slot]
                self.replay.on_reset_answer(slot, ok, msg, self.now)

    def run(self, until_updates: int, max_time: float) -> None:
        """Deliver messages and fire timers until the learner made ``until_updates`` updates or
        ``max_time`` virtual seconds passed."""
        while self.learner.updates < until_updates and self.now < max_time:
            timers = [self._next_tick, self._next_resend]
            if self._flush_at is not None:
                timers.append(self._flush_at)
            t_timer = min(timers)
            if self._q and self._q[0][0] <= t_timer:
                t, _, kind, slot, payload = heapq.heappop(self._q)
                self.now = max(self.now, t)
                self._deliver(kind, slot, payload)
                continue
            self.now = max(self.now, t_timer)
            if t_timer == self._flush_at:
                self._flush_at = None
                self.batch.flush(self.now)
            elif t_timer == self._next_tick:
                self._next_tick += self.tick_period
                self.replay.tick(self.now)
            else:
                self._next_resend += max(self.cfg.ros.resend_timeout / 4.0, 0.05)
                for k in self.sim.resend_due(self.now):
                    self.send("step_from_sim", k, self.sim.slots[k].last_step)


class _SimPort:
    def __init__(self, stack: VirtualStack):
        self.s = stack

    def publish(self, slot, step):
        self.s.send("step_from_sim", slot, step)

    def reject(self, kind, detail):
        self.s.rejected[f"sim/{kind}"] += 1


class _ReplayPort:
    def __init__(self, stack: VirtualStack):
        self.s = stack

    def publish_step(self, slot, step):
        self.s.send("step_from_replay", slot, step)

    def request_reset(self, slot):
        req = next(self.s._seq)
        self.s._pending_reset[slot] = req
        self.s.send("reset", slot, req)
        return True

    def cancel_reset(self, slot):
        self.s._pending_reset.pop(slot, None)

    def clear_pending(self, slot):
        pass

    def reject(self, kind, detail):
        self.s.rejected[f"replay/{kind}"] += 1

    def log(self, level, text):
        self.s.logs.append(("replay", level, text))


class _BatchPort:
    def __init__(self, stack: VirtualStack):
        self.s = stack

    def publish_action(self, slot, action, resend=False):
        self.s.send("action", slot, action)

    def arm_flush(self):
        self.s._flush_at = self.s.now + self.s.cfg.ros.batch_wait

    def cancel_flush(self):
        self.s._flush_at = None
