"""Joining the two halves of a step (observation and step record) by their key ``(episode, t)``."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from ppod_ros.core.protocol import StepMsg


class StepPairer:
    """Joins observations and step records of the slots by ``(episode, t)``.

    ``add_obs`` / ``add_record`` return the complete :class:`StepMsg` once both halves of a key
    are in, else ``None``. Unmatched halves are kept per slot up to ``max_pending`` keys (oldest
    dropped first: a half whose partner never comes, e.g. from a source that died).
    """

    def __init__(self, max_pending: int = 8):
        self.max_pending = max_pending
        self._obs: dict[int, OrderedDict] = {}
        self._rec: dict[int, OrderedDict] = {}
        self.dropped = 0

    def _put(self, table: dict, slot: int, key, value) -> None:
        d = table.setdefault(slot, OrderedDict())
        d[key] = value
        while len(d) > self.max_pending:
            d.popitem(last=False)
            self.dropped += 1

    def add_obs(self, slot: int, uid: int, t: int, obs: np.ndarray) -> StepMsg | None:
        rec = self._rec[slot].pop((uid, t), None) if slot in self._rec else None
        if rec is None:
            self._put(self._obs, slot, (uid, t), obs)
            return None
        rec.obs = obs
        return rec

    def add_record(self, slot: int, rec: StepMsg) -> StepMsg | None:
        """``rec``: a decoded step record (``obs=None``)."""
        obs = self._obs[slot].pop(rec.key, None) if slot in self._obs else None
        if obs is None:
            self._put(self._rec, slot, rec.key, rec)
            return None
        rec.obs = obs
        return rec

    def clear(self, slot: int | None = None) -> None:
        if slot is None:
            self._obs.clear()
            self._rec.clear()
        else:
            self._obs.pop(slot, None)
            self._rec.pop(slot, None)

    def pending(self, slot: int) -> int:
        return len(self._obs.get(slot, ())) + len(self._rec.get(slot, ()))
