"""Step sources for one env slot and the coordinator that decides each episode's source.

* :class:`LiveSlot` drives a gymnasium env: it starts an episode on request (no auto-reset), steps
  only on the action for its pending step, and echoes the behaviour log-prob of that action.
* :class:`ReplaySlot` serves a recorded :class:`~ppod_ros.core.episode.Episode` through the very same
  interface: first the episode's own ``s_0``, then one recorded step per action received, with the
  recorded action and behaviour log-prob 0 (probability 1). One recorded step per agent step: demos
  are recorded at the agent's step size (frame skip happens inside the env).
* :class:`Coordinator` owns the replay store, the per-slot schedule and the recorders. It records
  every live episode with the learner's value estimates, routes it to D_R / D_V when it ends,
  refreshes the stored values of a replayed D_V episode, and drops partial episodes of a lost source.

The in-process trainer wires these objects directly; ``sim_node`` wraps :class:`LiveSlot` and
``replay_node`` wraps :class:`Coordinator` and :class:`ReplaySlot`.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from ppod_ros.core.episode import Episode, EpisodeRecorder
from ppod_ros.core.protocol import ActionMsg, StepMsg, as_action_array, new_episode_uid


class StepError(ValueError):
    """An action that does not answer the source's pending step."""


class InvalidAction(ValueError):
    """An action that cannot be executed (NaN, wrong size, out of the discrete range)."""


def check_action(action_space, action: np.ndarray):
    """Validate a wire action against a gymnasium space and return what the env executes."""
    import gymnasium as gym

    a = as_action_array(action)
    if not np.all(np.isfinite(a)):
        raise InvalidAction(f"action {a.tolist()} is not finite")
    if isinstance(action_space, gym.spaces.Discrete):
        if a.size != 1:
            raise InvalidAction(f"discrete action needs 1 value, got {a.size}")
        idx = float(a[0])
        if idx != int(idx) or not (0 <= int(idx) - action_space.start < action_space.n):
            raise InvalidAction(
                f"action {idx} outside the discrete range [{action_space.start}, {action_space.start + action_space.n})"
            )
        return int(idx)
    if isinstance(action_space, gym.spaces.Box):
        if a.size != int(np.prod(action_space.shape)):
            raise InvalidAction(f"continuous action needs {int(np.prod(action_space.shape))} values, got {a.size}")
        # The learner's Gaussian is unbounded; the env executes the action clipped to its box.
        return np.clip(a.reshape(action_space.shape), action_space.low, action_space.high).astype(action_space.dtype)
    raise InvalidAction(f"unsupported action space {action_space}")


def live_seeds(cfg, slots: Iterable[int], sitting: int = 0, restarts: int = 0) -> dict[int, int]:
    """Slot ``k``'s env seed, the same in ``ppod train`` and in every sim_node: ``seed * 1000 + k``.
    A run resumed without its running world (``ppod train --resume`` of a PyBullet task) passes a
    ``sitting`` other than 0 (the learner's updates), and a sim_node the launcher restarted passes
    its ``restarts``: either gives every slot a new seed drawn from them all, so that the episodes
    do not begin again from the first start positions."""
    if sitting == 0 and restarts == 0:
        return {int(k): cfg.seed * 1000 + int(k) for k in slots}
    # SeedSequence pads its entropy with zeros, so restarts 0 gives the seeds [x, sitting] gave
    more = [int(sitting), int(restarts)]
    return {int(k): int(np.random.SeedSequence([cfg.seed * 1000 + int(k), *more]).generate_state(1)[0]) for k in slots}


class LiveSlot:
    """One live env slot in lockstep."""

    def __init__(self, env, seed: int | None = None):
        self.env = env
        self._seed = seed
        self._seeded = False
        self.pending_key: tuple[int, int] | None = None
        self.done = True
        self.info: dict = {}

    def start(self, uid: int | None = None) -> StepMsg:
        uid = new_episode_uid() if uid is None else int(uid)
        if not self._seeded:
            obs, self.info = self.env.reset(seed=self._seed)
            self._seeded = True
        else:
            obs, self.info = self.env.reset()
        self.pending_key = (uid, 0)
        self.done = False
        return StepMsg(episode=uid, t=0, obs=np.asarray(obs))

    def step(self, msg: ActionMsg) -> StepMsg:
        if self.done or self.pending_key is None:
            raise StepError(f"action for {msg.key}: no step pending (episode finished or not started)")
        if msg.key != self.pending_key:
            raise StepError(f"action for {msg.key} but the pending step is {self.pending_key}")
        executed = check_action(self.env.action_space, msg.action)
        obs, reward, terminated, truncated, self.info = self.env.step(executed)
        uid, t = self.pending_key
        self.done = bool(terminated or truncated)
        self.pending_key = (uid, t + 1)
        return StepMsg(
            episode=uid,
            t=t + 1,
            obs=np.asarray(obs),
            reward=float(reward),
            terminated=bool(terminated),
            truncated=bool(truncated),
            action=as_action_array(msg.action),
            logp=float(msg.logp),
        )


class ReplaySlot:
    """Serves one recorded episode as if it were being played: recorded actions, log-prob 0."""

    def __init__(self, episode: Episode, uid: int | None = None):
        self.episode = episode
        self.uid = new_episode_uid() if uid is None else int(uid)
        self.pending_key: tuple[int, int] | None = None
        self.done = True

    def start(self, uid: int | None = None) -> StepMsg:
        if uid is not None:
            self.uid = int(uid)
        self.pending_key = (self.uid, 0)
        self.done = len(self.episode) == 0
        return StepMsg(episode=self.uid, t=0, obs=self.episode.obs[0])

    def step(self, msg: ActionMsg) -> StepMsg:
        if self.done or self.pending_key is None:
            raise StepError(f"action for {msg.key}: the replayed episode is finished")
        if msg.key != self.pending_key:
            raise StepError(f"action for {msg.key} but the pending step is {self.pending_key}")
        ep = self.episode
        t = self.pending_key[1]
        last = t + 1 == len(ep)
        terminated = bool(ep.terminated[t])
        # A recording that stops without an end flag (cut by the time limit of the recorder) ends as a truncation.
        truncated = bool(ep.truncated[t]) or (last and not terminated)
        self.done = last or terminated or truncated
        self.pending_key = (self.uid, t + 1)
        return StepMsg(
            episode=self.uid,
            t=t + 1,
            obs=ep.obs[t + 1],
            reward=float(ep.rewards[t]),
            terminated=terminated,
            truncated=truncated,
            action=np.asarray(ep.actions[t], dtype=np.float64).reshape(-1),
            logp=0.0,
        )


@dataclass
class Decision:
    kind: str  # 'live' | 'dr' | 'dv'
    index: int | None = None
    episode: Episode | None = None


class Coordinator:
    """Replay store + per-slot schedule + recorders, for every slot (one central copy).

    Live episodes are recorded from the step/action stream and handed to the store when they end
    (successes to D_R with a schedule step, failures to D_V). A replayed D_V episode collects the
    learner's current values and refreshes the stored ones when it ends. Replayed episodes are not
    re-added: only live play produces new episodes.
    """

    def __init__(
        self,
        store,
        num_slots: int,
        seed: int = 0,
        task: str = "",
        window: int = 100,
        record: bool | None = None,
        add_successes: bool = True,
    ):
        from ppod_ros.algo.replay import EpisodeScheduler

        self.store = store
        self.num_slots = num_slots
        self.task = task
        self.scheduler = EpisodeScheduler(store, num_slots, seed)
        self.current: list[Decision | None] = [None] * num_slots
        self.recorders = [EpisodeRecorder() for _ in range(num_slots)]
        self.replay_values: list[dict[int, float]] = [dict() for _ in range(num_slots)]
        self.live_results: deque = deque(maxlen=window)  # (success, return, length)
        self.live_episodes = 0
        self.live_frames = 0
        self.replayed_frames = 0
        self.lost_episodes = 0
        self.add_successes = add_successes  # False: D_R holds the demonstrations only (PPO+BC without reward buffer)
        # Called with every success that joined D_R (the replay node saves the store durably there).
        self.on_success: Callable[[Episode], None] | None = None
        self.running: list[list[float]] = [[0.0, 0] for _ in range(num_slots)]  # return, length of the live episode
        # Recording live episodes only matters if anything is ever replayed (rho or phi > 0).
        st = store.stats()
        self.record = (st.get("rho", 0.0) + st.get("phi", 0.0) > 0) if record is None else record

    # -- episode starts ---------------------------------------------------------------------
    def next_source(self, slot: int) -> Decision:
        kind, index, episode = self.scheduler.choose(slot)
        d = Decision(kind, index, episode)
        self.current[slot] = d
        self.recorders[slot] = EpisodeRecorder()
        self.replay_values[slot] = {}
        return d

    # -- stream ----------------------------------------------------------------------------
    def observe_step(self, slot: int, msg: StepMsg) -> None:
        d = self.current[slot]
        if d is None:
            return
        if d.kind == "live":
            run = self.running[slot]
            if msg.t == 0:
                run[0], run[1] = 0.0, 0
            else:
                self.live_frames += 1
                run[0] += msg.reward
                run[1] += 1
            if self.record:
                self.recorders[slot].on_step(msg)
            elif msg.done:
                self._count_live(run[0] > self.store.success_threshold, run[0], int(run[1]))
        elif msg.t > 0:
            self.replayed_frames += 1

    def observe_action(self, slot: int, msg: ActionMsg) -> Episode | None:
        """Record the learner's answer; returns the finished live episode once it is complete."""
        d = self.current[slot]
        if d is None:
            return None
        if d.kind == "live":
            if not self.record:
                return None
            ep = self.recorders[slot].on_action(msg)
            if ep is not None:
                self._finish_live(slot, ep)
            return ep
        if d.kind == "dv" and math.isfinite(msg.value):
            self.replay_values[slot][msg.t] = float(msg.value)
        return None

    def episode_finished(self, slot: int) -> None:
        """The slot's episode is over (its last step was answered): refresh D_V values if needed."""
        d = self.current[slot]
        if d is not None and d.kind == "dv" and d.episode is not None:
            vals = np.full(len(d.episode) + 1, np.nan)
            for t, v in self.replay_values[slot].items():
                if 0 <= t < vals.size:
                    vals[t] = v
            self.store.refresh_values(d.index, vals, episode=d.episode)
        self.current[slot] = None

    def source_lost(self, slot: int) -> None:
        """The slot's source died mid-episode: the partial episode never enters D_R or D_V."""
        d = self.current[slot]
        if d is not None and d.kind == "live":
            self.recorders[slot].abort()
            self.lost_episodes += 1
        self.current[slot] = None

    def _finish_live(self, slot: int, ep: Episode) -> None:
        ep.meta.setdefault("task", self.task)
        ep.meta["source"] = "live"
        success = ep.ret > self.store.success_threshold
        ep.meta["success"] = bool(success)
        if success and not self.add_successes:
            pass
        else:
            self.store.add_episode(ep)
            if success and self.on_success is not None:
                self.on_success(ep)  # the replay node makes it durable before the next decision
        self._count_live(success, ep.ret, len(ep))

    def _count_live(self, success: bool, ret: float, length: int) -> None:
        self.live_episodes += 1
        self.live_results.append((bool(success), float(ret), int(length)))

    # -- persistence -----------------------------------------------------------------------
    def live_state(self) -> dict:
        """The live-play record (the success window and the frame and episode counts), saved with
        the store so that a restarted run's success rate goes on over the same last episodes
        instead of a fresh, short window (3 successes in the first 4 episodes would read 0.75)."""
        return {
            "results": [list(r) for r in self.live_results],
            "live_episodes": self.live_episodes,
            "live_frames": self.live_frames,
            "replayed_frames": self.replayed_frames,
            "lost_episodes": self.lost_episodes,
        }

    def load_live_state(self, state: dict) -> None:
        self.live_results.clear()
        self.live_results.extend((bool(s), float(r), int(n)) for s, r, n in state.get("results", []))
        for key in ("live_episodes", "live_frames", "replayed_frames", "lost_episodes"):
            setattr(self, key, int(state.get(key, 0)))

    def persist(self) -> None:
        """Put what a restart needs besides the buffers into the store's ``extra``, to be saved with
        it: the source-choice RNG (``scheduler``: the schedule goes on instead of starting its random
        sequence again) and the live-play record (``live``). The trainer and the replay node both
        call this right before they save the store; :meth:`restore` reads it back."""
        self.store.extra["scheduler"] = self.scheduler.state_dict()
        self.store.extra["live"] = self.live_state()

    def restore(self) -> None:
        """Continue from what :meth:`persist` left in a loaded store (nothing, if it holds none)."""
        if "scheduler" in self.store.extra:
            self.scheduler.load_state_dict(self.store.extra["scheduler"])
        if "live" in self.store.extra:
            self.load_live_state(self.store.extra["live"])

    # -- reporting -------------------------------------------------------------------------
    @property
    def source_counts(self) -> list[dict[str, int]]:
        """Each slot's episodes by source (``live``, ``dr``, ``dv``): the scheduler's own counts,
        which :meth:`persist` saves, so that they go on after a restart instead of starting at 0."""
        return self.scheduler.counts

    def success_rate(self) -> float:
        if not self.live_results:
            return float("nan")
        return float(np.mean([s for s, _, _ in self.live_results]))

    def mean_return(self) -> float:
        if not self.live_results:
            return float("nan")
        return float(np.mean([r for _, r, _ in self.live_results]))

    def mean_length(self) -> float:
        if not self.live_results:
            return float("nan")
        return float(np.mean([n for _, _, n in self.live_results]))

    def stats(self) -> dict:
        s = dict(self.store.stats())
        total = self.scheduler.totals()
        s.update(
            success_rate=self.success_rate(),
            mean_return=self.mean_return(),
            mean_length=self.mean_length(),
            live_episodes=self.live_episodes,
            live_frames=self.live_frames,
            replayed_frames=self.replayed_frames,
            lost_episodes=self.lost_episodes,
            episodes_live=total["live"],
            episodes_dr=total["dr"],
            episodes_dv=total["dv"],
        )
        return s

    def diagnostics(self) -> dict:
        """:meth:`stats`, each slot's episodes by source (``slot<k>/live``, ``/dr``, ``/dv``) and
        D_V's priorities p_i as a JSON list (``dv_priorities``: ``ppod view`` plots them; not a
        float, so readers of numbers skip it): the replay node's ``/diagnostics``."""
        d = self.stats()
        for k, c in enumerate(self.source_counts):
            d.update({f"slot{k}/{kind}": c.get(kind, 0) for kind in ("live", "dr", "dv")})
        pr = map(float, self.store.dv_priorities())
        d["dv_priorities"] = json.dumps([round(p, 6) if math.isfinite(p) else None for p in pr])
        return d
