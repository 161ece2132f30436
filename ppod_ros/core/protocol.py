"""The step protocol, transport-agnostic.

One env slot exchanges two kinds of message with the learner:

* :class:`StepMsg` (source -> learner), published by whichever source drives the slot: the
  simulator for a live episode, the replay node for a replayed one. ``t == 0`` starts an episode.
  A step record at ``t`` carries the observation ``s_t`` together with what led to it: the reward
  ``r_t`` received on arriving there, the episode-end flags of ``s_t``, the action ``a_{t-1}``
  that was actually executed and the behaviour log-probability of that action (the simulator
  echoes the learner's, a replay reports 0, i.e. probability 1).
* :class:`ActionMsg` (learner -> source): for step ``(episode, t)`` the action the learner chose
  in ``s_t``, its log-probability and the value estimate ``V(s_t)``. The learner also answers the
  last step of an episode (so its value is recorded); sources ignore an action for a finished
  episode.

Lockstep: a source publishes step ``t + 1`` only after it received the action for step ``t``.
Episodes never auto-reset: the scheduler starts every episode.

The key ``(episode, t)`` pairs observation and step record unambiguously. ``episode`` is a random
uid in ``[1, 2**31)`` drawn per episode by the source that starts it (see :func:`new_episode_uid`),
so it also fits a ``builtin_interfaces/Time.sec`` field.

There is deliberately no "source" field anywhere: the learner cannot branch on it.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field

import numpy as np

EPISODE_UID_MAX = 2**31 - 1


def new_episode_uid() -> int:
    """A fresh random episode uid in ``[1, 2**31)``."""
    return 1 + secrets.randbelow(EPISODE_UID_MAX - 1)


def as_action_array(action) -> np.ndarray:
    """Actions travel as 1-D float64 arrays; a discrete action is a length-1 array of its index."""
    return np.atleast_1d(np.asarray(action, dtype=np.float64)).reshape(-1)


@dataclass
class StepMsg:
    episode: int
    t: int
    obs: np.ndarray
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False
    action: np.ndarray | None = None  # executed a_{t-1}; None at t == 0
    logp: float = 0.0  # behaviour log-prob of ``action``; 0 at t == 0 and on replays

    @property
    def key(self) -> tuple[int, int]:
        return (self.episode, self.t)

    @property
    def done(self) -> bool:
        return bool(self.terminated or self.truncated)


@dataclass
class ActionMsg:
    episode: int
    t: int
    action: np.ndarray = field(default_factory=lambda: np.zeros(1))
    logp: float = 0.0
    value: float = 0.0

    @property
    def key(self) -> tuple[int, int]:
        return (self.episode, self.t)
