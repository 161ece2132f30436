"""Who serves each slot, by DDS endpoint: a restarted source shows up as a publisher never seen before.

A simulator killed with ``kill -9`` says nothing: its endpoints stay in the DDS graph until their
lease expires (about 20 s with Fast DDS's defaults), so the number of publishers on a slot's topic
does not drop when it dies, and rises only for a moment when its replacement comes. What does
change at once is the set of endpoint GIDs: the respawned process has new ones. :class:`PeerWatch`
keeps the last set seen per slot and reports the new ones; the replay node polls the step topics'
publishers (``Node.get_publishers_info_by_topic``, without its own) and tells its session
(:meth:`ppod_ros.core.sessions.replay_slots.ReplaySession.on_source_restarted`).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable


class PeerWatch:
    """The publishers of each slot's step topic, by identity (``gid``) and owner (node name)."""

    def __init__(self) -> None:
        self._known: dict[int, dict[Hashable, str]] = {}
        self.polls = 0

    def update(self, slot: int, peers: Iterable[tuple[Hashable, str]]) -> list[str]:
        """The slot's publishers now, as ``(gid, node name)`` pairs (without the caller's own).

        Returns the nodes of the publishers that are new since the last call, once the slot has
        had a publisher: the first one seen is the source we start with, not a restart (it may
        be discovered after its reset service already answered). A source that went away cleanly
        (its endpoints removed at once) and came back is a restart too."""
        self.polls += 1
        now = dict(peers)
        known = self._known.get(slot)
        if known is None or now:  # an empty look keeps the last sources: what comes next is new to them
            self._known[slot] = now
        if not known:
            return []
        return [node for gid, node in now.items() if gid not in known]
