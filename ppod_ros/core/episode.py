"""Episodes: the unit stored in D_R / D_V, and the recorder that builds one from a slot's stream.

An :class:`Episode` holds ``s_0 .. s_T`` and the ``T`` transitions between them (see its docstring
for the alignment). :class:`EpisodeRecorder` builds an Episode from the StepMsgs and ActionMsgs of
one slot; :func:`episode_to_steps` gives an Episode as the StepMsgs a replay serves (recorded
actions, logp 0). On disk an episode is one rosbag2 MCAP bag: :mod:`ppod_ros.io.bags`.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ppod_ros.core.protocol import ActionMsg, StepMsg

log = logging.getLogger(__name__)

WARN_INTERVAL = 10.0  # seconds between two recorder warnings in the log (all recorders of a process)
_warned = [-float("inf"), 0]  # time of the last warning, warnings suppressed since


def _warn_throttled(problem: str) -> None:
    """One recorder warning per ``WARN_INTERVAL`` s in the log; the rest are counted there (and
    every problem stays in its recorder's ``problems``)."""
    now = time.monotonic()
    if now - _warned[0] < WARN_INTERVAL:
        _warned[1] += 1
        return
    more = f" ({_warned[1]} more recorder problems in the last {now - _warned[0]:.0f} s)" if _warned[1] else ""
    log.warning("episode recorder: %s%s", problem, more)
    _warned[0], _warned[1] = now, 0


@dataclass
class Episode:
    """One whole episode, aligned so that ``actions[t]`` was executed in ``obs[t]``.

    obs:        (T+1, *obs_shape)  s_0 ... s_T (single frames, not stacked)
    actions:    (T, act_dim) float64, the executed a_t (discrete: act_dim 1, the index)
    rewards:    (T,) float64, r_{t+1} received on arriving in s_{t+1}
    terminated: (T,) bool, s_{t+1} is terminal
    truncated:  (T,) bool, s_{t+1} ends the episode by time limit
    logps:      (T,) float64, behaviour log-prob of a_t
    values:     (T+1,) float64, V(s_t) as the learner estimated it (NaN where unknown)
    meta:       task, seed, success, return, length, source, ...
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    logps: np.ndarray
    values: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def ret(self) -> float:
        return float(np.sum(self.rewards))

    @property
    def ends_terminal(self) -> bool:
        """``s_T`` is a terminal state (not a time-limit cut): ``V(s_T)`` is no estimate of any return."""
        return bool(len(self) and self.terminated[-1])

    @property
    def success(self) -> bool:
        """Success as recorded in ``meta`` (set by whoever knows the task's rule)."""
        return bool(self.meta.get("success", False))


def validate_episode(ep: Episode) -> None:
    """Raise ``ValueError`` unless the arrays of ``ep`` have the documented shapes."""
    T = len(ep)
    checks = (
        ("obs", ep.obs.shape[:1], (T + 1,)),
        ("actions", ep.actions.shape[:1], (T,)),
        ("terminated", ep.terminated.shape, (T,)),
        ("truncated", ep.truncated.shape, (T,)),
        ("logps", ep.logps.shape, (T,)),
        ("values", ep.values.shape, (T + 1,)),
    )
    for name, got, want in checks:
        if tuple(got) != want:
            raise ValueError(f"episode of {T} steps: {name} has leading shape {tuple(got)}, expected {want}")
    if ep.actions.ndim != 2:
        raise ValueError(f"actions must be (T, act_dim), got {ep.actions.shape}")
    if ep.rewards.ndim != 1:
        raise ValueError(f"rewards must be (T,), got {ep.rewards.shape}")


# ---------------------------------------------------------------------------------------------
# recording a live stream, and serving an episode as a replay
# ---------------------------------------------------------------------------------------------
class EpisodeRecorder:
    """Builds an :class:`Episode` from the StepMsgs and ActionMsgs of one slot, in arrival order.

    ``on_step(msg)`` / ``on_action(msg)`` return the finished Episode once it is complete, else None:

    * the terminal (terminated or truncated) StepMsg ends the episode; with ``wait_for_value`` (the
      default) the Episode is returned by the ``on_action`` that answers that last step, so that
      ``values[T] = V(s_T)`` is known; without it, by the terminal ``on_step`` itself;
    * if a new episode starts (a ``t == 0`` StepMsg) before the last answer came, that ``on_step``
      returns the finished episode with ``values[T] = NaN``; :meth:`finish` does the same on demand.

    A StepMsg whose key does not continue the current episode (another uid, a jump in t, a t > 0
    with no episode running) aborts the partial episode and is reported (``problems``, the log and
    the ``on_problem`` callback); a ``t == 0`` message then starts a new episode, anything else is
    dropped until the next ``t == 0``. ActionMsgs for other keys are ignored (counted as stale).
    Values that arrive for earlier steps of the current episode are still recorded.

    ``meta`` is copied into every episode, plus ``episode_uid``, ``length``, ``return`` and (with
    ``success_threshold`` given) ``success = return > success_threshold``.
    """

    def __init__(
        self,
        meta: dict | None = None,
        *,
        wait_for_value: bool = True,
        success_threshold: float | None = None,
        on_problem=None,
        copy_obs: bool = True,
    ):
        self.meta = dict(meta or {})
        self.wait_for_value = wait_for_value
        self.success_threshold = success_threshold
        self.on_problem = on_problem
        self.copy_obs = copy_obs
        self.problems: deque[str] = deque(maxlen=100)
        self.n_aborted = 0
        self.n_stale_actions = 0
        self.n_finished = 0
        self._reset()

    def _reset(self) -> None:
        self.uid: int | None = None
        self._obs: list[np.ndarray] = []
        # per step: (reward, terminated, truncated, logp, t, action or None at t = 0)
        self._steps: list[tuple] = []
        self._values: dict[int, float] = {}
        self._done = False

    @property
    def active(self) -> bool:
        """An episode (running or awaiting its last value) is held."""
        return self.uid is not None

    @property
    def t(self) -> int:
        """The last step recorded (-1 when idle)."""
        return len(self._steps) - 1

    def _report(self, problem: str) -> None:
        self.problems.append(problem)
        _warn_throttled(problem)
        if self.on_problem is not None:
            self.on_problem(problem)

    def abort(self) -> None:
        """Drop the partial (or finished but not yet returned) episode."""
        if self.uid is not None:
            self.n_aborted += 1
        self._reset()

    def finish(self) -> Episode | None:
        """Return the episode if it has ended (its last value still missing: NaN), else None."""
        if self.uid is None or not self._done:
            return None
        return self._build()

    def on_step(self, msg: StepMsg) -> Episode | None:
        finished = None
        if self.uid is not None and self._done:
            if msg.t == 0:
                finished = self._build()  # the last answer never came: values[T] stays NaN
            else:
                self._report(f"step {msg.key} after the end of episode {self.uid} at t = {self.t}: dropped")
                return None
        if self.uid is not None and (msg.episode != self.uid or msg.t != self.t + 1):
            self._report(
                f"step {msg.key} does not continue episode {self.uid} at t = {self.t}: "
                f"partial episode of {self.t} steps dropped"
            )
            self.abort()
        if self.uid is None:
            if msg.t != 0:
                self._report(f"step {msg.key} with no episode running (waiting for t = 0): dropped")
                return finished
            self.uid = int(msg.episode)
        action = None
        if msg.t > 0:
            if msg.action is None:
                self._report(f"step {msg.key} carries no action: partial episode dropped")
                self.abort()
                return finished
            action = np.array(msg.action, dtype=np.float64).reshape(-1)
            if len(self._steps) > 1 and action.size != self._steps[1][5].size:
                self._report(
                    f"step {msg.key}: action of size {action.size}, earlier "
                    f"{self._steps[1][5].size}: partial episode dropped"
                )
                self.abort()
                return finished
        obs = np.array(msg.obs, copy=True) if self.copy_obs else np.asarray(msg.obs)
        if self._obs and obs.shape != self._obs[0].shape:
            self._report(
                f"step {msg.key}: observation of shape {obs.shape}, earlier "
                f"{self._obs[0].shape}: partial episode dropped"
            )
            self.abort()
            return finished
        self._obs.append(obs)
        self._steps.append(
            (float(msg.reward), bool(msg.terminated), bool(msg.truncated), float(msg.logp), msg.t, action)
        )
        if msg.terminated or msg.truncated:
            self._done = True
            if not self.wait_for_value:
                return finished if finished is not None else self._build()
        return finished

    def on_action(self, msg: ActionMsg) -> Episode | None:
        if self.uid is None or msg.episode != self.uid or not 0 <= msg.t <= self.t:
            self.n_stale_actions += 1
            return None
        self._values[int(msg.t)] = float(msg.value)
        if self._done and msg.t == self.t:
            return self._build()
        return None

    def _build(self) -> Episode:
        T = len(self._steps) - 1
        act_dim = self._steps[1][5].size if T > 0 else 1
        actions = np.empty((T, act_dim), dtype=np.float64)
        rewards = np.empty(T, dtype=np.float64)
        term = np.empty(T, dtype=bool)
        trunc = np.empty(T, dtype=bool)
        logps = np.empty(T, dtype=np.float64)
        for i, (r, te, tr, lp, _t, a) in enumerate(self._steps[1:]):
            actions[i], rewards[i], term[i], trunc[i], logps[i] = a, r, te, tr, lp
        values = np.full(T + 1, np.nan)
        for t, v in self._values.items():
            values[t] = v
        meta = dict(self.meta)
        ret = float(np.sum(rewards))
        meta.update(episode_uid=self.uid, length=T, **{"return": ret})
        if self.success_threshold is not None:
            meta["success"] = bool(ret > self.success_threshold)
        ep = Episode(
            obs=np.stack(self._obs),
            actions=actions,
            rewards=rewards,
            terminated=term,
            truncated=trunc,
            logps=logps,
            values=values,
            meta=meta,
        )
        self.n_finished += 1
        self._reset()
        return ep


def episode_to_steps(ep: Episode, uid: int) -> list[StepMsg]:
    """The StepMsgs a replay of ``ep`` serves, t = 0..T: recorded observation, reward, flags and
    executed action, behaviour log-prob 0 (probability 1); ``action`` is None at t = 0."""
    out = [
        StepMsg(
            episode=int(uid), t=0, obs=ep.obs[0], reward=0.0, terminated=False, truncated=False, action=None, logp=0.0
        )
    ]
    for t in range(1, len(ep) + 1):
        out.append(
            StepMsg(
                episode=int(uid),
                t=t,
                obs=ep.obs[t],
                reward=float(ep.rewards[t - 1]),
                terminated=bool(ep.terminated[t - 1]),
                truncated=bool(ep.truncated[t - 1]),
                action=np.array(ep.actions[t - 1], dtype=np.float64),
                logp=0.0,
            )
        )
    return out
