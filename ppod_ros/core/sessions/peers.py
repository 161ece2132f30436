"""Who serves each slot: a restarted source (:class:`PeerWatch`) and slots served twice or not at all
across machines (:class:`SlotCoverage`).

A restarted source shows up as a publisher never seen before.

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


# --- which simulator serves each slot, across hosts ---------------------------------------------
def slots_scope(namespace: str, slot_prefix: str) -> str:
    """The ``slots_in`` value of a node's ``/diagnostics`` status: its namespace and slot prefix,
    the slots it works on. sim_node announces it, the replay node and the learner read only the
    statuses of their own scope, so stacks in other namespaces of the same domain are not theirs."""
    return f"{namespace.rstrip('/')}/{slot_prefix}"


def learner_updating(values: dict[str, str], scope: str) -> bool | None:
    """From one ``/diagnostics`` status: whether the learner of ``scope`` (``slots_in``) is in a
    PPO update (its ``updating`` value), or None when the status is not that learner's."""
    if values.get("slots_in") != scope or "updating" not in values:
        return None
    return values["updating"].strip().lower() in ("1", "true")


def format_slots(slots: Iterable[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``'0-2,5,7-8'`` (empty: ``''``)."""
    out: list[str] = []
    run: list[int] = []
    for k in sorted(set(slots)):
        if run and k == run[-1] + 1:
            run.append(k)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [k]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


def parse_slots(text: str, num_slots: int | None = None) -> list[int]:
    """``'0-3'``, ``'4'``, ``'0-1,6-7'`` -> the slots, sorted; ``ValueError`` naming what is wrong.

    With ``num_slots``, every slot must be in ``0 .. num_slots - 1``."""
    slots: set[int] = set()
    for part in str(text).replace(" ", "").split(","):
        if not part:
            raise ValueError(f"slots {text!r}: an empty range (write e.g. 0-3 or 0-1,6-7)")
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"slots {text!r}: {part!r} is not N or A-B") from None
        if a < 0 or b < a:
            raise ValueError(f"slots {text!r}: {part!r} is not a range A-B with 0 <= A <= B")
        slots.update(range(a, b + 1))
    if num_slots is not None and max(slots) >= num_slots:
        raise ValueError(f"slots {text!r}: the config has {num_slots} slots (0-{num_slots - 1})")
    return sorted(slots)


class _Instance:
    __slots__ = ("name", "slots", "first", "last")

    def __init__(self, name: str, slots: frozenset[int], now: float):
        self.name, self.slots, self.first, self.last = name, slots, now, now


class SlotCoverage:
    """Which simulator *instances* serve each slot, from what they announce every period.

    Every ``sim_node`` says on ``/diagnostics`` which slots it serves and who it is (``instance``:
    host, pid and a random token: unique across the machines of a run, unlike node names). The replay node feeds
    those announcements here and reports, per slot, when it is served by no simulator or by more
    than one, which with sims on several machines (``ppod launch --nodes sim --slots A-B``) is
    a mistake in the slot ranges: the learner would get two streams for one slot.

    * An instance is *live* while it has announced within ``stale_after`` seconds.
    * A killed-and-respawned sim is not a second server: the new instance *supersedes* the old
      one for the slots they share once it announces, and the old one, dead, never announces
      again. Two instances serve a slot twice only when each has announced since the other
      first did, which a dead one cannot.
    * A slot is unserved when no live instance serves it, from ``grace`` seconds after the start
      (sims take a few seconds to build their envs).
    """

    def __init__(self, num_slots: int, stale_after: float, grace: float, now: float):
        self.num_slots = num_slots
        self.stale_after = stale_after
        self.grace = grace
        self.t0 = now
        self._inst: dict[str, _Instance] = {}
        self._reported: tuple[frozenset[int], dict[int, tuple[str, ...]]] = (frozenset(), {})

    def announce(self, instance: str, name: str, slots: Iterable[int], now: float) -> None:
        s = frozenset(k for k in slots if 0 <= k < self.num_slots)
        inst = self._inst.get(instance)
        if inst is None:
            inst = self._inst[instance] = _Instance(name, s, now)
        inst.name, inst.slots, inst.last = name, s, now

    def announce_status(self, name: str, values: dict[str, str], scope: str, now: float) -> None:
        """One ``/diagnostics`` status (``ppod/<node>``, its key/value strings): an announcement if it
        carries ``instance`` and ``slots`` for this ``scope`` (``slots_in``, the namespace and slot
        prefix), else ignored, as is a malformed slot list."""
        if "instance" not in values or "slots" not in values or values.get("slots_in") != scope:
            return
        try:
            slots = parse_slots(values["slots"]) if values["slots"] else []
        except ValueError:
            return
        self.announce(values["instance"], name.removeprefix("ppod/"), slots, now)

    def servers(self, now: float) -> dict[int, list[str]]:
        """Per slot, the names (``name@instance``) of the live instances serving it."""
        for key in [k for k, i in self._inst.items() if now - i.last > self.stale_after]:
            del self._inst[key]  # forgotten: a stale instance that comes back is announced anew
        out: dict[int, list[str]] = {k: [] for k in range(self.num_slots)}
        for key, inst in self._inst.items():
            for k in inst.slots:
                rivals = [o for o in self._inst.values() if o is not inst and k in o.slots]
                # superseded: a rival appeared after this one last spoke (a respawn of a dead sim)
                if any(o.first > inst.last for o in rivals):
                    continue
                out[k].append(f"{inst.name}@{key}")
        return out

    def problems(self, now: float) -> tuple[list[int], dict[int, list[str]]]:
        """``(unserved slots, {slot: its servers} for slots served more than once)``."""
        servers = self.servers(now)
        unserved = [k for k, s in servers.items() if not s] if now - self.t0 >= self.grace else []
        twice = {k: sorted(s) for k, s in servers.items() if len(s) > 1}
        return unserved, twice

    def changes(self, now: float) -> list[tuple[str, str]]:
        """``(level, text)`` log lines for what changed since the last call (nothing when nothing did)."""
        unserved, twice = self.problems(now)
        old_unserved, old_twice = self._reported
        lines: list[tuple[str, str]] = []
        new_unserved = frozenset(unserved)
        if new_unserved - old_unserved:
            lines.append(
                (
                    "warning",
                    f"slots {format_slots(new_unserved - old_unserved)}: served by no sim_node (nothing announced "
                    f"for {self.stale_after:g} s); start one with `ppod launch CONFIG --nodes sim --slots A-B`",
                )
            )
        if old_unserved - new_unserved:
            lines.append(("info", f"slots {format_slots(old_unserved - new_unserved)}: served again"))
        now_twice = {k: tuple(v) for k, v in twice.items()}
        by_servers: dict[tuple[str, ...], list[int]] = {}
        for k, v in now_twice.items():
            if old_twice.get(k) != v:
                by_servers.setdefault(v, []).append(k)
        for v, ks in by_servers.items():
            lines.append(
                (
                    "error",
                    f"slots {format_slots(ks)}: served by {len(v)} sim_nodes at once ({', '.join(v)}): "
                    "give each machine its own --slots range",
                )
            )
        fixed = [k for k in old_twice if k not in now_twice]
        if fixed:
            lines.append(("info", f"slots {format_slots(fixed)}: served by one sim_node again"))
        self._reported = (new_unserved, now_twice)
        return lines

    def stats(self, now: float) -> dict[str, str]:
        unserved, twice = self.problems(now)
        return {"slots/unserved": format_slots(unserved), "slots/served_twice": format_slots(twice)}
