"""PeerWatch: a restarted source is a publisher GID never seen before, whatever the counts do."""

from __future__ import annotations

from ppod_ros.core.sessions.peers import PeerWatch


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
