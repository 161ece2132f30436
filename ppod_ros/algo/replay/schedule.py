"""Priorities (``P(i) = q_i^alpha / sum_k q_k^alpha``), the schedule of Eq. 5 and the per-slot
choice of each episode's source. The maths is written out in :mod:`ppod_ros.algo.replay`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ppod_ros.core.episode import Episode

if TYPE_CHECKING:
    from ppod_ros.algo.replay.buffers import ReplayStore

PRIORITY_EPS = 1e-6
SOURCES = ("live", "dr", "dv")


# ---------------------------------------------------------------------------------------------
# priorities
# ---------------------------------------------------------------------------------------------
def episode_priority(values, terminal: bool = False) -> float:
    """p = max_t V(s_t) over the finite values; ``-inf`` for an episode without any. ``terminal``:
    ``s_T`` is a terminal state, so ``V(s_T)`` is left out: the critic is never trained there (GAE
    bootstraps 0), and its guess must not rank a failure that ended in a crash."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if terminal:
        v = v[:-1]
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else -math.inf


PRIORITY_SHIFTS = ("nonneg", "min")


def sampling_probabilities(priorities, alpha: float, eps: float = PRIORITY_EPS, shift: str = "nonneg") -> np.ndarray:
    """P(i) = q_i^alpha / sum_k q_k^alpha with q_i = p_i - m + eps (``-inf`` entries: q = eps);
    m = min(0, min_k p_k) for ``shift='nonneg'``, m = min_k p_k for ``shift='min'``."""
    if shift not in PRIORITY_SHIFTS:
        raise ValueError(f"priority shift must be one of {PRIORITY_SHIFTS}, got {shift!r}")
    p = np.asarray(priorities, dtype=np.float64).reshape(-1)
    if p.size == 0:
        return np.zeros(0)
    finite = np.isfinite(p)
    if not finite.any():
        return np.full(p.size, 1.0 / p.size)
    m = p[finite].min()
    if shift == "nonneg":
        m = min(m, 0.0)
    q = np.full(p.size, eps)
    q[finite] = p[finite] - m + eps
    logits = float(alpha) * np.log(q)
    logits -= logits.max()
    w = np.exp(logits)
    return w / w.sum()


# ---------------------------------------------------------------------------------------------
# schedule (Eq. 5)
# ---------------------------------------------------------------------------------------------
@dataclass
class Schedule:
    """rho, phi and the buffer capacities, annealed by Eq. 5 on every success (see module doc)."""

    rho0: float
    phi0: float
    dv_capacity0: int
    dr_capacity0: int
    rho: float = field(init=False)
    phi: float = field(init=False)
    dv_capacity: int = field(init=False)
    dr_capacity: int = field(init=False)
    n_successes: int = field(init=False, default=0)

    def __post_init__(self):
        self.rho0, self.phi0 = float(self.rho0), float(self.phi0)
        self.dv_capacity0, self.dr_capacity0 = int(self.dv_capacity0), int(self.dr_capacity0)
        if not (0.0 <= self.rho0 <= 1.0 and 0.0 <= self.phi0 <= 1.0 and self.rho0 + self.phi0 <= 1.0 + 1e-12):
            raise ValueError(f"need 0 <= rho, phi and rho + phi <= 1 (got rho={self.rho0}, phi={self.phi0})")
        if self.dv_capacity0 < 0 or self.dr_capacity0 < 0:
            raise ValueError(f"capacities must be >= 0 (got |D_V|_0={self.dv_capacity0}, |D_R|={self.dr_capacity0})")
        if self.phi0 > 0 and self.dv_capacity0 == 0:
            raise ValueError("phi > 0 needs a D_V capacity > 0")
        self.rho, self.phi = self.rho0, self.phi0
        self.dv_capacity, self.dr_capacity = self.dv_capacity0, self.dr_capacity0
        self.n_successes = 0

    @property
    def delta(self) -> float:
        """phi0 / |D_V|_0: the probability moved from phi to rho per success."""
        return self.phi0 / self.dv_capacity0 if self.dv_capacity0 else 0.0

    @property
    def total_capacity(self) -> int:
        """|D| = |D_R| + |D_V|, constant."""
        return self.dv_capacity + self.dr_capacity

    @property
    def exhausted(self) -> bool:
        """Annealing is over (D_V's capacity is 0): further successes change nothing."""
        return self.dv_capacity == 0

    def on_success(self) -> bool:
        """Apply Eq. 5 once; returns whether anything changed (False once clipped)."""
        self.n_successes += 1
        if self.dv_capacity <= 0:
            return False
        d = self.delta
        self.rho += d
        self.phi -= d
        self.dv_capacity -= 1
        self.dr_capacity += 1
        if self.dv_capacity == 0:  # the clip point: snap away rounding
            self.phi = 0.0
            self.rho = self.rho0 + self.phi0
        self.phi = max(self.phi, 0.0)
        self.rho = min(self.rho, self.rho0 + self.phi0)
        return True

    def after(self, n_successes: int) -> Schedule:
        """The schedule after ``n_successes`` successes from this one's start (closed form)."""
        n = int(n_successes)
        if n < 0:
            raise ValueError("n_successes must be >= 0")
        s = Schedule(self.rho0, self.phi0, self.dv_capacity0, self.dr_capacity0)
        k = min(n, self.dv_capacity0)
        s.rho = self.rho0 + k * self.delta
        s.phi = self.phi0 - k * self.delta
        if k == self.dv_capacity0:
            s.phi, s.rho = 0.0, self.rho0 + self.phi0
        s.dv_capacity = self.dv_capacity0 - k
        s.dr_capacity = self.dr_capacity0 + k
        s.n_successes = n
        return s

    def state_dict(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "rho0",
                "phi0",
                "dv_capacity0",
                "dr_capacity0",
                "rho",
                "phi",
                "dv_capacity",
                "dr_capacity",
                "n_successes",
            )
        }

    @classmethod
    def from_state(cls, state: dict) -> Schedule:
        s = cls(state["rho0"], state["phi0"], state["dv_capacity0"], state["dr_capacity0"])
        s.rho, s.phi = float(state["rho"]), float(state["phi"])
        s.dv_capacity, s.dr_capacity = int(state["dv_capacity"]), int(state["dr_capacity"])
        s.n_successes = int(state["n_successes"])
        return s


# ---------------------------------------------------------------------------------------------
# per-slot scheduler
# ---------------------------------------------------------------------------------------------
class EpisodeScheduler:
    """Decides each new episode's source per env slot (called when the slot's previous one ends).

    ``seed``: its own RNG; ``None`` shares the store's :attr:`ReplayStore.rng` (persisted with the
    store). Keeps per-slot counts of the sources chosen.
    """

    def __init__(self, store: ReplayStore, num_slots: int, seed: int | None = None):
        if num_slots < 1:
            raise ValueError("num_slots must be >= 1")
        self.store = store
        self.num_slots = int(num_slots)
        self.rng = store.rng if seed is None else np.random.default_rng(seed)
        self.counts = [{s: 0 for s in SOURCES} for _ in range(self.num_slots)]

    def choose(self, slot: int) -> tuple[str, int | None, Episode | None]:
        """``('live', None, None)``, ``('dr', id, episode)`` or ``('dv', id, episode)``."""
        if not 0 <= slot < self.num_slots:
            raise IndexError(f"slot {slot} outside 0..{self.num_slots - 1}")
        src = self.store.sample_source(self.rng)
        if src == "dr":
            idx, ep = self.store.sample_dr(self.rng)
        elif src == "dv":
            idx, ep = self.store.sample_dv(self.rng)
        else:
            idx, ep = None, None
        self.counts[slot][src] += 1
        return src, idx, ep

    def totals(self) -> dict[str, int]:
        return {s: sum(c[s] for c in self.counts) for s in SOURCES}

    def state_dict(self) -> dict:
        return {
            "counts": [dict(c) for c in self.counts],
            "rng": self.rng.bit_generator.state,
            "shared_rng": self.rng is self.store.rng,
        }

    def load_state_dict(self, state: dict) -> None:
        counts = state.get("counts") or []
        for i, c in enumerate(counts[: self.num_slots]):
            self.counts[i] = {s: int(c.get(s, 0)) for s in SOURCES}
        if not state.get("shared_rng") and self.rng is not self.store.rng and state.get("rng"):
            self.rng.bit_generator.state = state["rng"]
