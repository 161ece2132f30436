"""A node started after a kill -9 keeps off the dead process's shared-memory port
(``ppod_ros.ros.environment.hold_dead_shm_ports``): Fast DDS would take it, and the writers that
outlived the dead process would never reach the new node there (docs/ros.md, Troubleshooting)."""

from __future__ import annotations

import fcntl
import os
import signal
import time
from pathlib import Path

import pytest

from ppod_ros.ros import environment as rosenv

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "test_corridor.yaml"


def _locked_elsewhere(path: Path) -> bool:
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # closing drops a lock this test took
    return False


def test_only_the_dead_ports_of_the_domain_are_held(monkeypatch, tmp_path):
    monkeypatch.setattr(rosenv, "SHM_DIR", tmp_path)
    monkeypatch.setattr(rosenv, "_held_ports", {})
    low = rosenv.PORT_BASE + rosenv.DOMAIN_GAIN * 42
    dead, alive, other = (
        tmp_path / f"fastrtps_port{p}_el" for p in (low + 11, low + 13, low + rosenv.DOMAIN_GAIN + 11)
    )
    for f in (dead, alive, other, tmp_path / f"fastrtps_port{low + 15}", tmp_path / "fastrtps_1234abcd_el"):
        f.write_bytes(b"")
    owner = os.open(alive, os.O_RDONLY)  # a live owner: its lock is held (here by another open file)
    fcntl.flock(owner, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        assert rosenv.hold_dead_shm_ports(42) == [low + 11]
        assert _locked_elsewhere(dead)  # held now, for the life of the process
        assert not _locked_elsewhere(other)  # another domain's: left alone
        assert rosenv.hold_dead_shm_ports(42) == []  # held once
    finally:
        os.close(owner)
        for fd in rosenv._held_ports.values():
            os.close(fd)


@pytest.mark.ros
def test_a_node_started_after_a_kill_does_not_take_the_dead_ones_port(node_procs, ros_env, ros_domain):
    if not rosenv.SHM_DIR.is_dir():
        pytest.skip("no /dev/shm: Fast DDS has no shared-memory transport here")
    low = rosenv.PORT_BASE + rosenv.DOMAIN_GAIN * ros_domain

    def held_ports(proc, besides=frozenset()) -> set[int]:
        """The domain's unicast shared-memory ports whose lock file the process holds open: the one
        Fast DDS listens on, and those it keeps from others; waits for one not in ``besides``."""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert proc.alive(), proc.output()[-2000:]
            held = set()
            for fd in Path(f"/proc/{proc.pid}/fd").iterdir():
                try:
                    name = Path(os.readlink(fd)).name
                except OSError:
                    continue
                digits = name.removeprefix("fastrtps_port").removesuffix("_el")
                if name.endswith("_el") and digits.isdigit() and low <= int(digits) < low + rosenv.DOMAIN_GAIN:
                    held.add(int(digits))
            if held - besides:
                return held
            time.sleep(0.1)
        raise AssertionError(f"no new shared-memory port of domain {ros_domain} in 60 s:\n{proc.output()[-2000:]}")

    first = node_procs("sim_node.node", "--params-file", CONFIG)
    (dead,) = held_ports(first)  # alone on the domain: its own port only
    os.killpg(first.pid, signal.SIGKILL)
    first.proc.wait(10)
    assert not _locked_elsewhere(rosenv.SHM_DIR / f"fastrtps_port{dead}_el")  # abandoned: Fast DDS's next pick
    second = node_procs("sim_node.node", "--params-file", CONFIG)
    # a port of its own beside the dead one, which it holds (Fast DDS alone would listen on the dead one)
    assert held_ports(second, besides={dead}) >= {dead}
