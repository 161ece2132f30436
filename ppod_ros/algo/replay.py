r"""The replay buffers of PPO+D (Libardi et al. 2021, Sec. 3.1; DESIGN.md §4) and the episode schedule.

Sources. Whenever an env slot's episode ends, its next episode is drawn from

* D_R (demonstrations and the agent's own successes) with probability rho,
* D_V (unsuccessful episodes with a high value estimate) with probability phi,
* the live environment with probability 1 - rho - phi            (rho + phi <= 1).

If a buffer is empty its probability goes to the live env. One uniform draw ``u`` per decision:
``dr`` if ``u < rho'``, ``dv`` if ``u < rho' + phi'``, else ``live`` (``rho'``, ``phi'`` zeroed for
empty buffers).

D_R. Starts with the demonstration(s) (:meth:`ReplayStore.add_demo`); every successful live episode
(return > ``success_threshold``) is appended; FIFO once it holds ``dr_capacity`` = |D_R|_0 entries;
the original demonstrations are never evicted while ``protect_demos`` (then the oldest agent
success goes first). Sampled uniformly.

D_V. Unsuccessful live episodes, prioritised by

    p_i = max_t V(s_t)                                  (NaN values ignored; no values: p_i = -inf)
    q_i = p_i - m + eps                                 (shift so that q_i > 0; eps = PRIORITY_EPS)
    P(i) = q_i^alpha / sum_k q_k^alpha                  (alpha = 10: an EXPONENT, not a factor)

with the shift ``m`` set by ``priority_shift``: ``'nonneg'`` (default) m = min(0, min_k p_k), i.e.
shift only as far as needed to make every p_i >= 0, so P(i) is the paper's p_i^alpha / sum p_k^alpha
whenever the priorities are already non-negative; ``'min'`` m = min_k p_k, always move the lowest
entry to eps (shift-invariant, but with alpha = 10 it concentrates nearly all the mass on the top
entries: q = (0, 0.05, 0.1) + eps gives P = (~0, 0.001, 0.999)). Computed in log space
(``exp(alpha log q_i - logsumexp)``) so alpha = 10 cannot overflow. eps (``PRIORITY_EPS = 1e-6``,
value units) only makes the shift well defined: one entry, or entries of equal priority, get equal
probability; entries with no values count as q = eps, the lowest possible. A new
unsuccessful episode enters while D_V has room; when D_V is full it replaces the lowest-priority
entry only if its own priority is strictly higher (ties: the oldest lowest entry goes). When a
D_V episode has been replayed its stored values are replaced by the current critic's
(:meth:`ReplayStore.refresh_values`) and its priority recomputed (paper: "values are only updated
for the replayed transitions"). While phi = 0 no episode enters D_V (it could never be replayed).

Schedule (Eq. 5), on every success added to D_R, with phi0 = phi at the start and |D_V|_0 the
initial D_V capacity:

    rho   <- rho + phi0 / |D_V|_0        phi   <- phi - phi0 / |D_V|_0
    |D_V| <- |D_V| - 1                   |D_R| <- |D_R| + 1        (|D| = |D_R| + |D_V| constant)

clipped so that phi >= 0, rho <= rho0 + phi0 and no capacity is negative: after |D_V|_0 successes
phi = 0, rho = rho0 + phi0, |D_V| = 0 and nothing changes any more. Closed form after n successes,
k = min(n, |D_V|_0): rho = rho0 + k phi0/|D_V|_0, phi = phi0 - k phi0/|D_V|_0, |D_V| = |D_V|_0 - k,
|D_R| = |D_R|(0) + k (:meth:`Schedule.after`). The increment is divided by |D_V|_0, not by the D_R
capacity (the authors' code did the latter). When the D_V capacity shrinks, D_V drops its
lowest-priority entries.

Capacities (paper, Appendix A: |D| = 51, |D_V|_0 = 50, |D_R|_0 = 51). The config gives
``dv_capacity`` = |D_V|_0 and ``dr_capacity`` = |D_R|_0, D_R's *maximum* size (= |D|). The Eq. 5
D_R capacity therefore starts at |D| - |D_V|_0 (= 1, the single demonstration) and reaches |D_R|_0
exactly when D_V's capacity is exhausted; D_R's FIFO bound is |D_R|_0 throughout. With one
demonstration the two coincide at every step (D_R gains one entry per success); with more
demonstrations than |D| - |D_V|_0 the fixed bound keeps the agent's first successes instead of
evicting them at once. A success always finds room (if protected demonstrations alone fill D_R,
the newest success is kept beyond the bound).

Persistence. :meth:`ReplayStore.save` writes every episode as one MCAP bag
(:func:`ppod_ros.io.bags.write_episode`) under ``episodes/`` and an ``index.json`` with the schedule,
the RNG state, the order of both buffers and which entries are demonstrations. Incremental: a bag is
written once per (entry, value revision); atomic: bags are written to temporary names and renamed,
the index is replaced atomically, and only then are bags no longer referenced deleted, so a crash at
any point leaves the previous or the new state. :meth:`ReplayStore.load` restores everything, so
the next samples after a restart are those the saved store would have drawn.

Not thread-safe: call from one thread (the replay node's single-threaded executor).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import shutil
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode
from ppod_ros.core.protocol import EPISODE_UID_MAX
from ppod_ros.io.bags import EpisodeFileError, read_episode, write_episode

log = logging.getLogger(__name__)

PRIORITY_EPS = 1e-6
INDEX_NAME = "index.json"
EPISODE_DIR = "episodes"
INDEX_FORMAT = "ppod_ros.replay"  # the on-disk format name (kept when the module moved)
INDEX_VERSION = 1

SOURCES = ("live", "dr", "dv")


class ReplayStoreError(ValueError):
    """A replay directory that cannot be loaded."""


# ---------------------------------------------------------------------------------------------
# priorities
# ---------------------------------------------------------------------------------------------
def episode_priority(values) -> float:
    """p = max_t V(s_t) over the finite values; ``-inf`` for an episode without any."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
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
# the store
# ---------------------------------------------------------------------------------------------
@dataclass
class _Entry:
    id: int  # stable, never reused: the "index" handed out by sample_dr / sample_dv
    ep: Episode
    kind: str  # 'dr' | 'dv'
    demo: bool = False
    priority: float = -math.inf
    rev: int = 0  # value revision: bumps on refresh, so save() writes a new bag

    @property
    def bag_name(self) -> str:
        return f"ep{self.id:08d}_r{self.rev:04d}.mcap"


class ReplayStore:
    """D_R, D_V and the schedule; one central copy (the replay node's). See the module docstring.

    Settings: :class:`ppod_ros.core.config.ReplayConfig`; ``seed`` seeds :attr:`rng`, the store's
    default RNG.

    Entries are addressed by stable integer ids (``index`` in the API): an id stays valid until its
    entry is evicted and is never reused, so a refresh that arrives after the entry was replaced is
    recognised and dropped.
    """

    def __init__(self, cfg: ReplayConfig | None = None, seed: int | None = None):
        c = ReplayConfig() if cfg is None else cfg
        self.cfg = c
        self.seed = seed
        self.alpha = float(c.alpha)
        self.priority_shift = str(c.priority_shift)
        if self.priority_shift not in PRIORITY_SHIFTS:
            raise ValueError(f"priority_shift must be one of {PRIORITY_SHIFTS} (got {self.priority_shift!r})")
        self.protect_demos = bool(c.protect_demos)
        self.success_threshold = float(c.success_threshold)
        self.refresh_enabled = bool(c.refresh_values)
        self.dr_max = int(c.dr_capacity)
        dv0 = int(c.dv_capacity)
        if self.dr_max < 1:
            raise ValueError(f"dr_capacity must be >= 1 (got {self.dr_max})")
        self.schedule = Schedule(c.rho, c.phi, dv0, max(0, self.dr_max - dv0))
        self.rng = np.random.default_rng(seed)
        self._dr: list[_Entry] = []  # FIFO order, oldest first
        self._dv: list[_Entry] = []  # admission order
        self._by_id: dict[int, _Entry] = {}
        self._next_id = 1
        self._dv_probs: np.ndarray | None = None
        self.counters = {
            k: 0
            for k in (
                "live_episodes",
                "dr_added",
                "dr_evicted",
                "dv_added",
                "dv_replaced",
                "dv_rejected",
                "dv_ignored",
                "dv_evicted",
                "refreshed",
                "refresh_dropped",
            )
        }
        self.extra: dict = {}  # caller state saved with the store (e.g. a scheduler's)
        self.load_problems: list[str] = []

    # -- properties ------------------------------------------------------------------------
    @property
    def rho(self) -> float:
        return self.schedule.rho

    @property
    def phi(self) -> float:
        return self.schedule.phi

    @property
    def dv_capacity(self) -> int:
        return self.schedule.dv_capacity

    @property
    def dr_capacity(self) -> int:
        """The Eq. 5 D_R capacity (see the module docstring; the FIFO bound is :attr:`dr_max`)."""
        return self.schedule.dr_capacity

    @property
    def n_successes(self) -> int:
        return self.schedule.n_successes

    def __len__(self) -> int:
        return len(self._dr) + len(self._dv)

    def dr_episodes(self) -> list[Episode]:
        return [e.ep for e in self._dr]

    def dv_episodes(self) -> list[Episode]:
        return [e.ep for e in self._dv]

    def demos(self) -> list[Episode]:
        """The demonstrations currently in D_R."""
        return [e.ep for e in self._dr if e.demo]

    def dr_ids(self) -> list[int]:
        return [e.id for e in self._dr]

    def dv_ids(self) -> list[int]:
        return [e.id for e in self._dv]

    def dv_priorities(self) -> np.ndarray:
        return np.array([e.priority for e in self._dv], dtype=np.float64)

    def get(self, index: int) -> Episode | None:
        e = self._by_id.get(int(index))
        return None if e is None else e.ep

    def is_demo(self, index: int) -> bool:
        e = self._by_id.get(int(index))
        return bool(e is not None and e.demo)

    # -- adding ------------------------------------------------------------------------------
    def _new_entry(self, ep: Episode, kind: str, demo: bool = False) -> _Entry:
        # Own copy of meta and values: values are refreshed in place, meta gets 'success'.
        ep = replace(ep, values=np.array(ep.values, dtype=np.float64, copy=True), meta=dict(ep.meta))
        e = _Entry(self._next_id, ep, kind, demo, episode_priority(ep.values))
        self._next_id += 1
        self._by_id[e.id] = e
        return e

    def _drop(self, e: _Entry) -> None:
        (self._dr if e.kind == "dr" else self._dv).remove(e)
        del self._by_id[e.id]
        if e.kind == "dv":
            self._dv_probs = None

    def add_demo(self, ep: Episode) -> int:
        """Put a demonstration into D_R (no schedule step); returns its id."""
        e = self._new_entry(ep, "dr", demo=True)
        e.ep.meta.setdefault("source", "demo")
        self._dr.append(e)
        self._enforce_dr(newest=None)
        return e.id

    def add_episode(self, ep: Episode) -> str:
        """Route a finished LIVE episode; returns what happened.

        ``'dr'``: a success (return > success_threshold), appended to D_R, schedule stepped once;
        ``'dv'``: a failure admitted to D_V; ``'rejected'``: D_V full and its priority not higher
        than the lowest; ``'ignored'``: D_V closed (phi = 0 or capacity 0).
        """
        self.counters["live_episodes"] += 1
        success = ep.ret > self.success_threshold
        if success:
            e = self._new_entry(ep, "dr")
            e.ep.meta["success"] = True
            self._dr.append(e)
            self.counters["dr_added"] += 1
            self._enforce_dr(newest=e)
            self.schedule.on_success()
            self._shrink_dv()
            return "dr"
        cap = self.schedule.dv_capacity
        if self.schedule.phi <= 0.0 or cap <= 0:
            self.counters["dv_ignored"] += 1
            return "ignored"
        p = episode_priority(ep.values)
        if len(self._dv) < cap:
            e = self._new_entry(ep, "dv")
            e.ep.meta["success"] = False
            self._dv.append(e)
            self._dv_probs = None
            self.counters["dv_added"] += 1
            return "dv"
        lowest = self._lowest_dv()
        if p > lowest.priority:
            self._drop(lowest)
            e = self._new_entry(ep, "dv")
            e.ep.meta["success"] = False
            self._dv.append(e)
            self._dv_probs = None
            self.counters["dv_replaced"] += 1
            return "dv"
        self.counters["dv_rejected"] += 1
        return "rejected"

    def _lowest_dv(self) -> _Entry:
        # lowest priority; among equals the oldest (smallest id)
        return min(self._dv, key=lambda e: (e.priority, e.id))

    def _shrink_dv(self) -> None:
        while len(self._dv) > max(self.schedule.dv_capacity, 0):
            self._drop(self._lowest_dv())
            self.counters["dv_evicted"] += 1

    def _enforce_dr(self, newest: _Entry | None) -> None:
        while len(self._dr) > self.dr_max:
            victim = next((e for e in self._dr if e is not newest and not (e.demo and self.protect_demos)), None)
            if victim is None:
                if newest is not None:
                    log.warning(
                        "D_R: %d protected demonstrations fill the capacity %d; keeping the newest success beyond it",
                        sum(e.demo for e in self._dr),
                        self.dr_max,
                    )
                break
            self._drop(victim)
            self.counters["dr_evicted"] += 1

    # -- sampling ----------------------------------------------------------------------------
    def source_probabilities(self) -> dict[str, float]:
        """P(dr), P(dv), P(live) for the next decision (empty buffers give theirs to live)."""
        pr = self.schedule.rho if self._dr else 0.0
        pv = self.schedule.phi if self._dv else 0.0
        return {"dr": pr, "dv": pv, "live": max(0.0, 1.0 - pr - pv)}

    def sample_source(self, rng: np.random.Generator | None = None) -> str:
        """'dr' | 'dv' | 'live' with probabilities rho, phi, 1 - rho - phi (one uniform draw)."""
        rng = self.rng if rng is None else rng
        pr = self.schedule.rho if self._dr else 0.0
        pv = self.schedule.phi if self._dv else 0.0
        u = rng.random()
        if u < pr:
            return "dr"
        if u < pr + pv:
            return "dv"
        return "live"

    def sample_dr(self, rng: np.random.Generator | None = None) -> tuple[int, Episode]:
        """A D_R entry, uniformly: ``(id, episode)``."""
        if not self._dr:
            raise LookupError("D_R is empty")
        rng = self.rng if rng is None else rng
        e = self._dr[int(rng.integers(len(self._dr)))]
        return e.id, e.ep

    def dv_probabilities(self) -> np.ndarray:
        """P(i) for the D_V entries in :meth:`dv_ids` order."""
        if self._dv_probs is None:
            self._dv_probs = sampling_probabilities(self.dv_priorities(), self.alpha, shift=self.priority_shift)
        return self._dv_probs

    def sample_dv(self, rng: np.random.Generator | None = None) -> tuple[int, Episode]:
        """A D_V entry with P(i) = q_i^alpha / sum_k q_k^alpha (one uniform draw): ``(id, episode)``."""
        if not self._dv:
            raise LookupError("D_V is empty")
        rng = self.rng if rng is None else rng
        probs = self.dv_probabilities()
        i = int(np.searchsorted(np.cumsum(probs), rng.random() * probs.sum(), side="right"))
        e = self._dv[min(i, len(self._dv) - 1)]
        return e.id, e.ep

    def refresh_values(self, index: int, values, episode: Episode | None = None) -> bool:
        """Store the current critic's values for a D_V entry that was just replayed.

        ``values``: V(s_t) for t = 0.. (at most T+1 entries; NaN entries keep the stored value, so
        an interrupted replay refreshes what it saw). ``episode``: if given, the refresh applies
        only if the entry still holds this very episode object. Returns whether it was applied
        (False: the entry was evicted meanwhile, is not in D_V, or refreshing is disabled).
        """
        e = self._by_id.get(int(index)) if index is not None else None
        if not self.refresh_enabled or e is None or e.kind != "dv" or (episode is not None and e.ep is not episode):
            self.counters["refresh_dropped"] += 1
            return False
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        stored = e.ep.values
        if v.size > stored.size:
            raise ValueError(f"{v.size} values for an episode of {stored.size} states")
        fresh = ~np.isnan(v)
        if fresh.any():
            stored[: v.size][fresh] = v[fresh]
            e.priority = episode_priority(stored)
            e.rev += 1
            self._dv_probs = None
        self.counters["refreshed"] += 1
        return True

    # -- reporting --------------------------------------------------------------------------
    def stats(self) -> dict:
        pr = self.dv_priorities()
        finite = pr[np.isfinite(pr)]
        s = {
            "rho": self.schedule.rho,
            "phi": self.schedule.phi,
            "dr_size": len(self._dr),
            "dv_size": len(self._dv),
            "dr_capacity": self.schedule.dr_capacity,
            "dv_capacity": self.schedule.dv_capacity,
            "dr_max": self.dr_max,
            "n_successes": self.schedule.n_successes,
            "n_demos": sum(e.demo for e in self._dr),
            "dv_priority_max": float(finite.max()) if finite.size else float("nan"),
            "dv_priority_min": float(finite.min()) if finite.size else float("nan"),
        }
        s.update(self.counters)
        return s

    # -- persistence ------------------------------------------------------------------------
    def _bag_uid(self, e: _Entry) -> int:
        uid = e.ep.meta.get("episode_uid")
        if isinstance(uid, (int, np.integer)) and 1 <= int(uid) <= EPISODE_UID_MAX:
            return int(uid)
        return (e.id - 1) % EPISODE_UID_MAX + 1

    def snapshot(self) -> ReplayStore:
        """A copy that :meth:`save` can write from another thread while this store keeps changing:
        entry lists, schedule, counters and RNG are copied; episodes are shared (they do not change
        after they enter the store) except the values and meta of D_V entries, which a refresh
        updates in place."""
        snap = copy.copy(self)

        def entry(e: _Entry) -> _Entry:
            e2 = replace(e)
            if e.kind == "dv":
                e2.ep = replace(e.ep, values=e.ep.values.copy(), meta=dict(e.ep.meta))
            return e2

        snap._dr = [entry(e) for e in self._dr]
        snap._dv = [entry(e) for e in self._dv]
        snap._by_id = {e.id: e for e in snap._dr + snap._dv}
        snap.schedule = copy.deepcopy(self.schedule)
        snap.counters = dict(self.counters)
        snap.extra = copy.deepcopy(self.extra)
        snap.rng = copy.deepcopy(self.rng)
        return snap

    def save(self, directory, extra: dict | None = None) -> Path:
        """Persist the store under ``directory`` (incremental, atomic); returns the index path."""
        d = Path(directory)
        epdir = d / EPISODE_DIR
        epdir.mkdir(parents=True, exist_ok=True)
        if extra is not None:
            self.extra = dict(extra)
        written = 0
        for e in self._dr + self._dv:
            p = epdir / e.bag_name
            if not p.exists():
                write_episode(p, e.ep, uid=self._bag_uid(e), start_ns=0)
                written += 1
        index = {
            "format": INDEX_FORMAT,
            "version": INDEX_VERSION,
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "cfg": {**dataclasses.asdict(self.cfg), "seed": self.seed},
            "schedule": self.schedule.state_dict(),
            "rng": self.rng.bit_generator.state,
            "next_id": self._next_id,
            "counters": self.counters,
            "dr": [{"id": e.id, "rev": e.rev, "demo": e.demo, "bag": f"{EPISODE_DIR}/{e.bag_name}"} for e in self._dr],
            "dv": [
                {
                    "id": e.id,
                    "rev": e.rev,
                    "bag": f"{EPISODE_DIR}/{e.bag_name}",
                    "priority": e.priority if math.isfinite(e.priority) else None,
                }
                for e in self._dv
            ],
            "extra": self.extra,
        }
        path = d / INDEX_NAME
        tmp = d / f".{INDEX_NAME}.tmp"
        with tmp.open("w") as f:
            json.dump(index, f, indent=1, default=_json_default)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(d)
        keep = {e.bag_name for e in self._dr + self._dv}
        for bag in epdir.iterdir():
            if bag.name in keep:
                continue
            if bag.name.startswith(".") and ".tmp-" in bag.name:  # an interrupted write
                if bag.is_dir():
                    shutil.rmtree(bag, ignore_errors=True)
                else:
                    bag.unlink(missing_ok=True)
            elif bag.suffix == ".mcap" and bag.name.startswith("ep"):
                bag.unlink(missing_ok=True)
        log.debug("replay store saved to %s (%d new bags)", d, written)
        return path

    @classmethod
    def load(
        cls, directory, cfg: ReplayConfig | None = None, seed: int | None = None, *, strict: bool = False
    ) -> ReplayStore:
        """Restore a store saved with :meth:`save`.

        The schedule, RNG state, buffer order, ids and demo flags come from the directory; the
        policies (``alpha``, ``priority_shift``, ``protect_demos``, ``success_threshold``, ``refresh_values``,
        ``dr_capacity`` as the FIFO bound) from ``cfg``, as on a fresh start. A bag that cannot be
        read is skipped with a warning (listed in :attr:`load_problems`), or raises with ``strict``.
        """
        d = Path(directory)
        path = d / INDEX_NAME
        if not path.exists():
            raise FileNotFoundError(f"{path}: no replay index (nothing saved here?)")
        try:
            index = json.loads(path.read_text())
            if index.get("format") != INDEX_FORMAT:
                raise ValueError(f"not a {INDEX_FORMAT} index")
            if int(index.get("version", 0)) > INDEX_VERSION:
                raise ValueError(f"index version {index['version']} is newer than this code ({INDEX_VERSION})")
        except (ValueError, TypeError) as exc:
            raise ReplayStoreError(f"{path}: unreadable replay index ({exc})") from None
        saved = dict(index.get("cfg") or {})
        known = {f.name for f in dataclasses.fields(ReplayConfig)}
        if cfg is None:
            cfg = ReplayConfig(**{k: v for k, v in saved.items() if k in known})
        for k in ("rho", "phi", "dv_capacity", "dr_capacity"):
            if k in saved and getattr(cfg, k) != saved[k]:
                log.warning(
                    "replay store %s: cfg %s = %r differs from the saved %r; the saved schedule is kept",
                    d,
                    k,
                    getattr(cfg, k),
                    saved[k],
                )
        store = cls(cfg, seed=saved.get("seed") if seed is None else seed)
        store.schedule = Schedule.from_state(index["schedule"])
        store.rng.bit_generator.state = index["rng"]
        store._next_id = int(index["next_id"])
        store.counters.update(index.get("counters") or {})
        store.extra = dict(index.get("extra") or {})
        for kind in ("dr", "dv"):
            for item in index.get(kind) or []:
                bag = d / item["bag"]
                try:
                    ep = read_episode(bag)
                except EpisodeFileError as exc:
                    if strict:
                        raise
                    store.load_problems.append(str(exc))
                    log.warning("replay store: skipping %s", exc)
                    continue
                e = _Entry(
                    int(item["id"]),
                    ep,
                    kind,
                    bool(item.get("demo", False)),
                    episode_priority(ep.values),
                    int(item.get("rev", 0)),
                )
                (store._dr if kind == "dr" else store._dv).append(e)
                store._by_id[e.id] = e
        return store


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class BackgroundSaver:
    """Saves a store to ``directory`` without stalling its owner: writing the bags of new entries
    takes seconds for camera episodes, so :meth:`save` with ``background`` writes a
    :meth:`ReplayStore.snapshot` from a thread (one save at a time; a trigger that finds one
    running is dropped, the next trigger saves again); without it, it waits and saves in place."""

    def __init__(self, store: ReplayStore, directory: Path, on_error=None):
        self.store, self.directory, self.on_error = store, Path(directory), on_error
        self._thread: threading.Thread | None = None

    def save(self, background: bool = False) -> None:
        if self._thread is not None and self._thread.is_alive():
            if background:
                return
            self._thread.join()
        if not background:
            self.store.save(self.directory)
            return
        self._thread = threading.Thread(
            target=self._write, args=(self.store.snapshot(),), daemon=True, name="replay-store-save"
        )
        self._thread.start()

    def _write(self, snap: ReplayStore) -> None:
        try:
            snap.save(self.directory)
        except Exception as exc:  # noqa: BLE001 - report, keep running; the next save retries
            if self.on_error is not None:
                self.on_error(f"saving the replay store to {self.directory} failed: {exc!r}")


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
