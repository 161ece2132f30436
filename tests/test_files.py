"""Crash-safe writes (ppod_ros.io.files): the old file or the new one, synced before the rename."""

from __future__ import annotations

import os

import pytest

from ppod_ros.io import files
from ppod_ros.io.files import atomic_write


def test_atomic_write_replaces_whole_and_syncs_file_then_directory(tmp_path, monkeypatch):
    target = tmp_path / "checkpoint.pt"
    target.write_bytes(b"old")
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):  # what is synced, and how many bytes it holds then (all of them: flushed first)
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"), os.fstat(fd).st_size))
        real_fsync(fd)

    monkeypatch.setattr(files.os, "fsync", fsync)
    monkeypatch.setattr(
        files.os, "replace", lambda a, b: (events.append(("replace", str(b), None)), real_replace(a, b))
    )
    atomic_write(target, lambda f: f.write(b"new contents"))
    assert target.read_bytes() == b"new contents"
    tmp = str(tmp_path / ".checkpoint.pt.tmp")
    # the bytes are synced under the temporary name, then renamed, then the directory entry synced
    dir_size = os.stat(tmp_path).st_size
    assert events == [("fsync", tmp, 12), ("replace", str(target), None), ("fsync", str(tmp_path), dir_size)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


def test_a_failed_write_keeps_the_old_file_and_leaves_nothing(tmp_path):
    target = tmp_path / "index.json"
    target.write_bytes(b"old")

    def half(f):
        f.write(b"half of it")
        raise KeyboardInterrupt  # also a Ctrl-C in the middle of a save

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, half)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.json"]


def test_a_directory_that_cannot_be_synced_is_skipped_a_file_is_not(tmp_path, monkeypatch):
    import errno

    def einval(fd):
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(files.os, "fsync", einval)
    files.fsync_path(tmp_path)  # a mount without directory fsync: the save still counts
    (tmp_path / "f").write_bytes(b"x")
    with pytest.raises(OSError):
        files.fsync_path(tmp_path / "f")


def test_a_killed_writers_leftover_is_overwritten(tmp_path):
    (tmp_path / ".model.pt.tmp").write_bytes(b"torn")
    atomic_write(tmp_path / "model.pt", lambda f: f.write(b"whole"))
    assert (tmp_path / "model.pt").read_bytes() == b"whole"
    assert not (tmp_path / ".model.pt.tmp").exists()


def test_checkpoints_are_written_through_atomic_write(tmp_path, monkeypatch):
    import torch

    from ppod_ros.algo import checkpoint

    calls = []
    monkeypatch.setattr(
        checkpoint, "atomic_write", lambda path, write: (calls.append(path), files.atomic_write(path, write))[1]
    )

    class Learner:
        def state_dict(self):
            return {"w": torch.ones(3)}

    path = checkpoint.save_checkpoint(tmp_path / "checkpoint.pt", Learner(), [{"frames": 1}])
    assert calls == [tmp_path / "checkpoint.pt"] and path == tmp_path / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    assert torch.equal(state["learner"]["w"], torch.ones(3)) and state["history"] == [{"frames": 1}]
