"""The learner: batched inference over env slots, rollout storage and the PPO(+D) update.

It receives :class:`~ppod_ros.core.protocol.StepMsg` and answers with
:class:`~ppod_ros.core.protocol.ActionMsg`. **No code path here depends on where a step came from**:
a replayed step is just a step whose executed action happens to be the recorded one and whose
behaviour log-prob is 0. PPO's ratio ``exp(logp_new - logp_behaviour)`` then equals
``pi_theta(a|s)`` on replayed steps, which is PPO+D's importance-sampling correction (Eq. 4).

Per slot the learner keeps the frame stack and the GRU state; both restart at every ``t == 0``.
It stores the *executed* action and the *behaviour* log-prob carried by the next step record, not
its own choice, so a source that executes something else (a replay, a tele-operator) is learned
from correctly.

Rollouts: every slot contributes ``num_steps`` transitions. A slot whose share is full is held
(its step is answered after the update, with the new policy); the update runs when all slots are
full. In-process all slots fill together; over ROS the hold absorbs jitter between slots. A slot
whose source is lost (a sim machine that died) would hold the update forever: the learner node's
session then runs it without that slot (:meth:`Learner.update_without`, after ``ros.update_timeout``
seconds of silence), dropping the slot's partial rows.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from ppod_ros.algo.models import build_model
from ppod_ros.algo.ppo import PPO
from ppod_ros.algo.storage import RolloutStorage
from ppod_ros.core.config import ModelConfig, PPOConfig
from ppod_ros.core.protocol import ActionMsg, StepMsg

# A behaviour log-prob of exactly 0 marks a replayed step (PPO+BC's mask, the live / replayed split
# of the update's statistics). A confident categorical can give a live action a float32 log-prob of
# exactly 0 (a logit gap of about 17 or more): the learner publishes this instead, which changes no
# ratio. Only an exact 0 is replaced (a Gaussian's log-density is often above 0).
LIVE_LOGP_MAX = -1e-30


@dataclass
class _Pending:
    key: tuple[int, int]
    obs: np.ndarray  # stacked observation s_t
    hidden: torch.Tensor  # hidden state carried into s_t (before any reset)
    start: bool
    value: float


class FrameStacker:
    """Per-slot frame stack over the last axis (images: channels; vectors: features)."""

    def __init__(self, k: int):
        self.k = k
        self.frames: deque = deque(maxlen=k)

    def reset(self, obs: np.ndarray) -> np.ndarray:
        self.frames = deque([obs] * self.k, maxlen=self.k)
        return self.get()

    def push(self, obs: np.ndarray) -> np.ndarray:
        self.frames.append(obs)
        return self.get()

    def get(self) -> np.ndarray:
        if self.k == 1:
            return self.frames[-1]
        frames = list(self.frames)
        f0 = frames[0]
        if f0.ndim < 2 or not all(f.flags.c_contiguous and f.shape == f0.shape for f in frames):
            return np.concatenate(frames, axis=-1)
        # Images: each pixel's channels as one opaque item, so the interleave copies a pixel at a
        # time rather than a byte at a time (1.7x faster for 84x84x3 frames); the same bytes.
        c = f0.shape[-1]
        pixels = [f.reshape(-1).view(f"V{c * f0.dtype.itemsize}") for f in frames]
        return np.stack(pixels, axis=-1).view(f0.dtype).reshape(*f0.shape[:-1], c * self.k)


def stacked_space(obs_space: gym.spaces.Box, k: int) -> tuple[tuple[int, ...], np.dtype]:
    shape = tuple(obs_space.shape)
    shape = shape[:-1] + (shape[-1] * k,)
    return shape, np.dtype(obs_space.dtype)


class Learner:
    """Batched inference, rollout storage and the update, for ``num_slots`` env slots.

    Built by :meth:`ppod_ros.experiment.Experiment.learner` from the ``model`` and ``ppo`` groups.
    ``reward_transform`` (GAIL) relabels a full rollout before returns are computed;
    ``on_update(learner)`` runs after every update (logging, checkpoints). ``on_updating(busy)``
    is told ``True`` before an update and ``False`` after it and its ``on_update`` (the learner
    node says so on ``/diagnostics``: the replay node does not take the silence for a lost slot).
    """

    def __init__(
        self,
        obs_space,
        action_space,
        num_slots: int,
        *,
        model: ModelConfig,
        ppo: PPOConfig,
        total_frames: int,
        bc_on_replays: bool = False,
        reward_transform=None,
        logger=None,
        update_threads: int | None = None,
    ):
        self.num_slots = num_slots
        self.action_space = action_space
        self.k = int(model.frame_stack)
        self.obs_shape, self.obs_dtype = stacked_space(obs_space, self.k)
        self.model = build_model(self.obs_shape, self.obs_dtype, action_space, model)
        self.ppo = PPO(self.model, ppo, bc_on_replays=bc_on_replays)
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        self.action_dim = 1 if self.discrete else int(np.prod(action_space.shape))
        self.num_steps = int(ppo.num_steps)
        self.storage = RolloutStorage(
            self.num_steps, num_slots, self.obs_shape, self.obs_dtype, self.action_dim, self.model.hidden_size
        )
        self.gamma = float(ppo.gamma)
        self.lam = float(ppo.gae_lambda)
        self.stackers = [FrameStacker(self.k) for _ in range(num_slots)]
        self.hidden = self.model.initial_state(num_slots)
        self.pending: list[_Pending | None] = [None] * num_slots
        self.joined = [False] * num_slots  # the slot's current episode has been seen since the start
        self.adopted = 0  # episodes joined mid-way (see act)
        self.replaced_held = 0  # held steps given up for a new episode's start (see act)
        self.partial_updates = 0  # updates run without some slots (update_without)
        self.dropped_rows = 0  # rows of those slots dropped then
        self._left_out: tuple[int, ...] = ()  # the slots the last update ran without
        self.held: dict[int, tuple[StepMsg, np.ndarray, bool]] = {}
        self.last_values = np.zeros(num_slots, dtype=np.float32)
        self.frames = 0  # transitions trained on (live and replayed alike)
        self.updates = 0
        self.total_frames = int(total_frames)
        self.last_update_stats: dict = {}
        self.logger = logger
        self.rejected: dict[str, int] = {}
        self._t0 = time.perf_counter()
        self._fps_mark = (time.perf_counter(), 0)
        self.fps = 0.0
        self.reward_transform = reward_transform
        self.update_threads = update_threads  # torch threads for the update (None: as for acting)
        self.on_update: Callable[[Learner], None] | None = None
        self.on_updating: Callable[[bool], None] | None = None

    # ------------------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.frames >= self.total_frames

    def _reject(self, kind: str, detail: str) -> None:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        if self.logger is not None and self.rejected[kind] == 1:
            self.logger(f"dropped {kind}: {detail} (further drops of this kind are counted, not logged)")

    def _truncate_last(self, slot: int, value: float) -> None:
        """End the slot's last stored transition by a time-limit truncation bootstrapped with
        ``value``, unless it already ends an episode."""
        t = int(self.storage.ptr[slot]) - 1
        if t >= 0 and not (self.storage.terminated[t, slot] or self.storage.truncated[t, slot]):
            self.storage.truncated[t, slot] = True
            self.storage.final_values[t, slot] = value

    def _abandon(self, slot: int) -> None:
        """The slot's episode stopped without an end flag (its source was lost): treat the last
        stored transition as a time-limit truncation bootstrapped with the value of the state it
        reached, so GAE never bootstraps across into the next episode."""
        p = self.pending[slot]
        if p is not None and not p.start:
            self._truncate_last(slot, p.value)
        self.pending[slot] = None

    def act(self, msgs: dict[int, StepMsg]) -> dict[int, ActionMsg]:
        """Answer the given steps; may run the PPO update (then held slots are answered too)."""
        ready: list[tuple[int, StepMsg, np.ndarray, bool]] = []
        for slot, msg in msgs.items():
            if not 0 <= slot < self.num_slots:
                self._reject("slot", f"slot {slot} outside 0..{self.num_slots - 1}")
                continue
            if slot in self.held:
                if msg.t != 0:
                    self._reject("step", f"slot {slot} sent {msg.key} while its step {self.held[slot][0].key} is held")
                    continue
                # A new episode: its source gave up the held one (a restarted replay node, a lost
                # source). The held step is never answered; the transition into it ends the slot's
                # share, truncated and bootstrapped with its value, and the new start is held instead.
                del self.held[slot]
                self._truncate_last(slot, float(self.last_values[slot]))
                self.replaced_held += 1
            obs = np.asarray(msg.obs)
            if msg.t == 0:
                if self.pending[slot] is not None:
                    self._abandon(slot)
                stacked = self.stackers[slot].reset(obs)
                start = True
            elif self.pending[slot] is None and not self.joined[slot]:
                # The first step this learner sees of the slot is mid-episode (a restarted learner, or
                # one that joined a running stack): learn from here, as from an episode start.
                self.adopted += 1
                if self.logger is not None and self.adopted == 1:
                    self.logger(f"slot {slot}: joined episode {msg.episode} at t = {msg.t}; learning from there")
                stacked = self.stackers[slot].reset(obs)
                start = True
            else:
                p = self.pending[slot]
                if p is None or p.key != (msg.episode, msg.t - 1):
                    expect = None if p is None else (p.key[0], p.key[1] + 1)
                    self._reject(
                        "step", f"slot {slot}: step {msg.key} does not follow the pending step (expected {expect})"
                    )
                    continue
                stacked = self.stackers[slot].push(obs)
                start = False
            self.joined[slot] = True
            ready.append((slot, msg, stacked, start))
        if not ready:
            return {}

        slots = [r[0] for r in ready]
        obs_b = np.stack([r[2] for r in ready])
        starts_b = np.array([r[3] for r in ready], dtype=np.float32)
        hidden_b = self.hidden[slots]
        with torch.no_grad():
            action, logp, value, new_hidden = self.model.act(
                torch.as_tensor(obs_b), hidden_b, torch.as_tensor(starts_b)
            )
        values = value.numpy().astype(np.float64)

        # Complete the transitions that these steps close.
        ins = [i for i, (_, _, _, start) in enumerate(ready) if not start]  # a joined episode closes nothing
        if ins:
            env_ids = np.array([slots[i] for i in ins])
            prev = [p for p in (self.pending[slots[i]] for i in ins) if p is not None]
            assert len(prev) == len(ins), "a continuing step always follows a pending one (checked above)"
            msgs_i = [ready[i][1] for i in ins]
            self.storage.insert(
                env_ids,
                obs=np.stack([p.obs for p in prev]),
                hidden=torch.stack([p.hidden for p in prev]) if self.model.hidden_size else None,
                starts=np.array([p.start for p in prev], dtype=np.float32),
                actions=np.stack([np.asarray(m.action, dtype=np.float64).reshape(-1) for m in msgs_i]),
                logps=np.array([m.logp for m in msgs_i], dtype=np.float32),
                values=np.array([p.value for p in prev], dtype=np.float32),
                rewards=np.array([m.reward for m in msgs_i], dtype=np.float32),
                terminated=np.array([m.terminated for m in msgs_i], dtype=np.float32),
                truncated=np.array([m.truncated for m in msgs_i], dtype=np.float32),
                final_values=np.array(
                    [values[i] if m.truncated else 0.0 for i, m in zip(ins, msgs_i)], dtype=np.float32
                ),
            )
            self.frames += len(ins)

        out: dict[int, ActionMsg] = {}
        for i, (slot, msg, stacked, start) in enumerate(ready):
            if self.storage.env_full(slot):
                # This slot's share is full: keep s_T's old-policy value for GAE, answer after the update.
                # (A start too: it closes nothing, but the step after it could not be stored. Its
                # slot's last transition then ends an episode, or is truncated here.)
                if start:
                    self._truncate_last(slot, float(self.storage.values[int(self.storage.ptr[slot]) - 1, slot]))
                self.last_values[slot] = values[i]
                self.held[slot] = (msg, stacked, start)
                self.pending[slot] = None
                continue
            out[slot] = self._answer(
                slot, msg, stacked, start, hidden_b[i], action[i], logp[i], values[i], new_hidden[i]
            )

        if len(self.held) == self.num_slots:
            out.update(self._update_and_release())
        return out

    def _answer(self, slot, msg, stacked, start, hidden_before, action, logp, value, new_hidden) -> ActionMsg:
        self.pending[slot] = None if msg.done else _Pending(msg.key, stacked, hidden_before, start, float(value))
        if self.model.hidden_size:
            self.hidden[slot] = new_hidden
        return ActionMsg(
            episode=msg.episode,
            t=msg.t,
            action=action.numpy().astype(np.float64).reshape(-1),
            logp=LIVE_LOGP_MAX if float(logp) == 0.0 else float(logp),
            value=float(value),
        )

    def _update(self, slots: list[int] | None = None) -> None:
        storage = self.storage if slots is None else self.storage.subset(slots)
        last = self.last_values if slots is None else self.last_values[slots]
        if self.reward_transform is not None:
            self.reward_transform(storage)
        storage.compute_returns(last, self.gamma, self.lam)
        # ppo.lr, set at every update (a resumed optimizer keeps the rate it was saved with); with
        # anneal_lr scaled by the share of the budget left before this rollout: 1 at the first update
        frac = 1.0
        if self.ppo.cfg.anneal_lr:
            frac = max(0.0, 1.0 - (self.frames - int(storage.ptr.sum())) / max(self.total_frames, 1))
        self.ppo.set_lr(float(self.ppo.cfg.lr) * frac)
        self.last_update_stats = self.ppo.update(storage)
        self.last_update_stats["lr"] = float(self.ppo.optimizer.param_groups[0]["lr"])
        self.storage.reset()

    def update_without(self, quiet) -> dict[int, ActionMsg]:
        """Run the update now with the held slots only, leaving out ``quiet`` ones (their source is
        lost: a sim machine that died), and answer the held slots. The quiet slots' partial rows are
        dropped, and not counted as frames; each one's next step starts its new share. Nothing
        happens (``{}``) unless some slots are held and every other slot is in ``quiet``."""
        quiet = set(quiet)
        missing = [k for k in range(self.num_slots) if k not in self.held]
        if not self.held or not set(missing) <= quiet:
            return {}
        dropped = int(self.storage.ptr[missing].sum())
        self.frames -= dropped
        self.dropped_rows += dropped
        self.partial_updates += 1
        if self.logger is not None and tuple(missing) != self._left_out:
            self.logger(
                f"update {self.updates + 1} and those after it without slots {', '.join(map(str, missing))}: "
                f"nothing from them for a while (ros.update_timeout); {dropped} of their rows dropped"
            )
        self._left_out = tuple(missing)
        return self._update_and_release(sorted(self.held))

    def _update_and_release(self, slots: list[int] | None = None) -> dict[int, ActionMsg]:
        if self.on_updating is None:
            return self._run_update(slots)
        self.on_updating(True)
        try:
            return self._run_update(slots)
        finally:
            self.on_updating(False)

    def _run_update(self, slots: list[int] | None) -> dict[int, ActionMsg]:
        acting = torch.get_num_threads()
        if self.update_threads and self.update_threads != acting:
            torch.set_num_threads(self.update_threads)
            try:
                self._update(slots)
            finally:
                torch.set_num_threads(acting)
        else:
            self._update(slots)
        if slots is None and self._left_out:
            if self.logger is not None:
                self.logger(f"update {self.updates + 1}: with every slot again")
            self._left_out = ()
        self.updates += 1
        now = time.perf_counter()
        t_prev, f_prev = self._fps_mark
        self.fps = (self.frames - f_prev) / max(now - t_prev, 1e-9)
        self._fps_mark = (now, self.frames)
        held, self.held = self.held, {}
        slots = sorted(held)
        obs_b = np.stack([held[s][1] for s in slots])
        starts_b = np.array([held[s][2] for s in slots], dtype=np.float32)
        hidden_b = self.hidden[slots]
        with torch.no_grad():
            action, logp, value, new_hidden = self.model.act(
                torch.as_tensor(obs_b), hidden_b, torch.as_tensor(starts_b)
            )
        values = value.numpy().astype(np.float64)
        out = {}
        for i, s in enumerate(slots):
            msg, stacked, start = held[s]
            out[s] = self._answer(s, msg, stacked, start, hidden_b[i], action[i], logp[i], values[i], new_hidden[i])
        if self.on_update is not None:
            self.on_update(self)
        return out

    def drop_in_flight(self) -> None:
        """Forget pending and held steps (after a restart): a slot's next step, an episode start or
        a step of a running episode, begins it anew."""
        self.pending = [None] * self.num_slots
        self.joined = [False] * self.num_slots
        self.held.clear()

    # ------------------------------------------------------------------------------------------
    def update_waits_for(self) -> dict[int, int]:
        """While some slots are held for the update: the slots it still waits for, with the rows
        each has of ``num_steps`` (empty when nothing is held). A slot that stays here while its
        source is quiet is what stalls training."""
        if not self.held:
            return {}
        return {k: int(self.storage.ptr[k]) for k in range(self.num_slots) if k not in self.held}

    def stats(self) -> dict:
        s = {
            "frames": self.frames,
            "updates": self.updates,
            "fps": self.fps,
            "adopted": self.adopted,
            "replaced_held": self.replaced_held,
            "partial_updates": self.partial_updates,
            "dropped_rows": self.dropped_rows,
        }
        s.update({f"loss/{k}" if k != "lr" else k: v for k, v in self.last_update_stats.items()})
        return s

    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.ppo.optimizer.state_dict(),
            # the rows of an unfinished rollout are not saved (a restart collects them again), so
            # neither are their frames: a resumed run's frame count, history and lr annealing go on
            # from the last update
            "frames": self.frames - int(self.storage.ptr.sum()),
            "updates": self.updates,
            "hidden": self.hidden.clone(),
            "pending": list(self.pending),
            "stackers": [list(s.frames) for s in self.stackers],
            "held": dict(self.held),
            "last_values": self.last_values.copy(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.ppo.optimizer.load_state_dict(state["optimizer"])
        self.frames = int(state["frames"])
        self.updates = int(state["updates"])
        self.hidden = state["hidden"].clone()
        self.pending = list(state["pending"])
        for s, frames in zip(self.stackers, state["stackers"]):
            s.frames = deque(frames or [], maxlen=self.k)
        self.held = dict(state["held"])
        self.last_values = state["last_values"].copy()
        self._fps_mark = (time.perf_counter(), self.frames)
