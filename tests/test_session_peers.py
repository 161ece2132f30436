"""PeerWatch: a restarted source is a publisher GID never seen before, whatever the counts do.
SlotCoverage: slots served by no simulator or by two, across machines, from their announcements."""

from __future__ import annotations

import pytest

from ppod_ros.core.sessions.peers import (
    PeerWatch,
    SlotCoverage,
    format_slots,
    learner_updating,
    parse_slots,
    slots_scope,
)


def test_the_first_source_is_the_baseline_and_a_new_gid_is_a_restart():
    w = PeerWatch()
    assert w.update(0, []) == []  # nothing yet
    assert w.update(0, [(b"a", "sim_node")]) == []  # the first source: discovered, not restarted
    assert w.update(0, [(b"a", "sim_node")]) == []
    # kill -9 and respawn: the dead endpoint lingers in the graph beside its replacement
    assert w.update(0, [(b"a", "sim_node"), (b"b", "sim_node")]) == ["sim_node"]
    assert w.update(0, [(b"a", "sim_node"), (b"b", "sim_node")]) == []
    assert w.update(0, [(b"b", "sim_node")]) == []  # the dead one's lease expired: nothing new
    assert w.polls == 6


def test_a_clean_exit_and_restart_is_a_restart_and_slots_are_independent():
    w = PeerWatch()
    assert w.update(0, [(b"x", "sim_node")]) == [] and w.update(1, [(b"y", "sim_node")]) == []
    assert w.update(0, []) == []  # shut down cleanly: its endpoints left at once
    assert w.update(0, []) == []
    assert w.update(0, [(b"z", "sim_node")]) == ["sim_node"]  # and came back as a new process
    assert w.update(1, [(b"y", "sim_node")]) == []


def test_slot_ranges_parse_and_format_both_ways():
    assert parse_slots("0-3") == [0, 1, 2, 3] and parse_slots("5") == [5]
    assert parse_slots("6-7, 0-1", 8) == [0, 1, 6, 7]
    assert format_slots([7, 0, 1, 2, 5, 8]) == "0-2,5,7-8" and format_slots([]) == ""
    for bad, why in (("3-1", "0 <= A <= B"), ("a-b", "not N or A-B"), ("0-3,", "empty"), ("-1", "not N or A-B")):
        with pytest.raises(ValueError, match=why):
            parse_slots(bad)
    with pytest.raises(ValueError, match="has 4 slots"):
        parse_slots("2-4", 4)


def _announce_every(cov, period, until, who, start=0.0):
    t = start
    while t <= until:
        for instance, name, slots in who:
            cov.announce(instance, name, slots, t)
        t += period


def test_two_machines_with_disjoint_ranges_cover_every_slot():
    cov = SlotCoverage(4, stale_after=3.0, grace=5.0, now=0.0)
    _announce_every(cov, 1.0, 10.0, [("b:11", "sim_node_0_1", [0, 1]), ("c:12", "sim_node_2_3", [2, 3])])
    assert cov.problems(10.0) == ([], {})
    assert cov.changes(10.0) == []
    assert cov.stats(10.0) == {"slots/unserved": "", "slots/served_twice": ""}


def test_a_slot_nobody_serves_is_reported_after_the_grace_then_its_return():
    cov = SlotCoverage(4, stale_after=3.0, grace=5.0, now=0.0)
    _announce_every(cov, 1.0, 4.0, [("b:11", "sim_node_0_1", [0, 1])])
    assert cov.problems(4.0) == ([], {})  # still in the start-up grace
    _announce_every(cov, 1.0, 6.0, [("b:11", "sim_node_0_1", [0, 1])], start=5.0)
    assert cov.problems(6.0)[0] == [2, 3]
    ((level, text),) = cov.changes(6.0)
    assert level == "warning" and text.startswith("slots 2-3: served by no sim_node")
    assert cov.changes(6.5) == []  # reported once, not every tick
    # host C dies: its announcements stop; after stale_after its slots are unserved
    cov2 = SlotCoverage(4, stale_after=3.0, grace=0.0, now=0.0)
    _announce_every(cov2, 1.0, 10.0, [("b:11", "b", [0, 1]), ("c:12", "c", [2, 3])])
    assert cov2.changes(10.0) == []
    _announce_every(cov2, 1.0, 13.0, [("b:11", "b", [0, 1])], start=11.0)
    assert cov2.problems(13.0)[0] == []  # c last spoke at 10: not stale yet at 13
    cov2.announce("b:11", "b", [0, 1], 13.5)
    assert cov2.problems(13.5)[0] == [2, 3]
    assert [lv for lv, _ in cov2.changes(13.5)] == ["warning"]
    _announce_every(cov2, 1.0, 20.0, [("b:11", "b", [0, 1])], start=14.5)
    cov2.announce("c:99", "c", [2, 3], 20.0)  # C comes back (a new process)
    assert cov2.changes(20.0) == [("info", "slots 2-3: served again")]


def test_two_live_sims_on_one_slot_are_reported_but_a_respawn_is_not():
    cov = SlotCoverage(4, stale_after=3.0, grace=0.0, now=0.0)
    # a sim killed with -9 at t=5 and respawned at 5.5: the old one never speaks again
    _announce_every(cov, 1.0, 5.0, [("a:1", "sim_node", [0, 1, 2, 3])])
    _announce_every(cov, 1.0, 8.0, [("a:2", "sim_node", [0, 1, 2, 3])], start=5.5)
    assert cov.problems(8.0) == ([], {})
    assert cov.changes(8.0) == []
    # two machines given overlapping ranges: both keep announcing
    cov = SlotCoverage(4, stale_after=3.0, grace=0.0, now=0.0)
    _announce_every(cov, 1.0, 3.0, [("b:11", "sim_node_0_2", [0, 1, 2]), ("c:12", "sim_node_2_3", [2, 3])])
    unserved, twice = cov.problems(3.0)
    assert unserved == [] and twice == {2: ["sim_node_0_2@b:11", "sim_node_2_3@c:12"]}
    ((level, text),) = cov.changes(3.0)
    assert level == "error" and text.startswith("slots 2: served by 2 sim_nodes at once")
    assert cov.stats(3.0)["slots/served_twice"] == "2"
    _announce_every(cov, 1.0, 6.0, [("b:11", "sim_node_0_2", [0, 1]), ("c:12", "sim_node_2_3", [2, 3])], start=4.0)
    assert cov.changes(6.0) == [("info", "slots 2: served by one sim_node again")]


def test_only_announcements_of_this_stack_count():
    cov = SlotCoverage(4, stale_after=3.0, grace=0.0, now=0.0)
    ann = {"instance": "b:1:x", "slots": "0-3", "slots_in": "/env"}
    cov.announce_status("ppod/sim_node", {**ann, "slots_in": "/robot2/env"}, "/env", 0.0)  # another stack
    cov.announce_status("ppod/learner_node", {"fps": "3"}, "/env", 0.0)  # not an announcement
    cov.announce_status("ppod/sim_node", {**ann, "instance": "c:2:y", "slots": "0-x"}, "/env", 0.0)  # malformed
    assert cov.problems(0.0)[0] == [0, 1, 2, 3]
    cov.announce_status("ppod/sim_node", ann, "/env", 0.5)
    assert cov.problems(0.5) == ([], {}) and cov.servers(0.5)[0] == ["sim_node@b:1:x"]


def test_the_slots_scope_is_the_namespace_and_the_slot_prefix():
    assert slots_scope("/", "env") == "/env"  # the root namespace
    assert slots_scope("/robot", "env") == slots_scope("/robot/", "env") == "/robot/env"


def test_the_learners_updating_flag_is_read_only_from_this_stacks_learner():
    ours = slots_scope("/", "env")
    assert learner_updating({"updating": "1", "slots_in": ours, "fps": "3"}, ours) is True
    assert learner_updating({"updating": "0", "slots_in": ours}, ours) is False
    assert learner_updating({"updating": "1", "slots_in": slots_scope("/b", "env")}, ours) is None  # another stack
    assert learner_updating({"slots_in": ours, "rho": "0.1"}, ours) is None  # not a learner's status
    assert learner_updating({"updating": "1"}, ours) is None  # no scope: not known to be ours
