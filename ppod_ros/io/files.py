"""Files that survive a crash: written whole under a temporary name, synced, then renamed.

A reader (``--resume``, the replay node restarting) finds either the previous file or the new
one, never a torn one, even after a power cut: the bytes are on disk (``fsync``) before the name
points at them, and the directory entry is synced after the rename.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def fsync_path(path: Path | str) -> None:
    """fsync a file, or a directory (its entries).

    A directory that cannot be synced (a file system without directory fsync, e.g. some FUSE,
    9p or virtiofs mounts, answers EINVAL) is skipped: the rename has happened, and refusing a
    save that worked would lose more than it protects. A file's fsync failing is raised.
    """
    directory = os.path.isdir(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except PermissionError:
        if directory:
            return
        raise
    try:
        os.fsync(fd)
    except OSError as exc:
        if not (directory and exc.errno in (errno.EINVAL, errno.ENOTSUP, errno.EBADF)):
            raise
    finally:
        os.close(fd)


def temporary_path(path: Path | str) -> Path:
    """Where :func:`atomic_write` writes ``path`` before the rename: ``.<name>.tmp`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp")


def atomic_write(path: Path | str, write: Callable[[BinaryIO], object], *, fsync: bool = True) -> Path:
    """Write ``path`` through ``write(f)`` (a binary file) so that a crash leaves the old file or the new.

    The temporary file is ``.<name>.tmp`` beside ``path`` (one writer per file; a killed writer's
    leftover is overwritten by the next write); it is removed if ``write`` raises.
    """
    path = Path(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync:
        fsync_path(path.parent)
    return path
