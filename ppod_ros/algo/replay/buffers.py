"""The buffers D_R and D_V: admission, FIFO and priority replacement, sampling, value refresh and
the Eq. 5 schedule applied on every success. The maths is written out in :mod:`ppod_ros.algo.replay`.

Not thread-safe: call from one thread (the replay node's single-threaded executor);
:meth:`ReplayStore.snapshot` gives a copy that another thread may save.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ppod_ros.algo.replay.schedule import (
    PRIORITY_SHIFTS,
    Schedule,
    episode_priority,
    sampling_probabilities,
)
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode

log = logging.getLogger(__name__)


class ReplayStoreError(ValueError):
    """A replay directory that cannot be loaded."""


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
        self._saved_bags: dict[str, set[str]] = {}  # episodes folder -> bags saved there (persistence.py)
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
        e = _Entry(self._next_id, ep, kind, demo, episode_priority(ep.values, ep.ends_terminal))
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
        p = episode_priority(ep.values, ep.ends_terminal)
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
            e.priority = episode_priority(stored, e.ep.ends_terminal)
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

    # -- persistence (ppod_ros/algo/replay/persistence.py) ----------------------------------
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
        from ppod_ros.algo.replay.persistence import save_store

        return save_store(self, directory, extra)

    @classmethod
    def load(
        cls, directory, cfg: ReplayConfig | None = None, seed: int | None = None, *, strict: bool = False
    ) -> ReplayStore:
        """Restore a store saved with :meth:`save` (see :func:`~ppod_ros.algo.replay.persistence.load_store`)."""
        from ppod_ros.algo.replay.persistence import load_store

        return load_store(directory, cfg, seed, strict=strict)
