"""The ROS 2 environment every process of the project runs with.

DDS discovery must stay on this machine (DESIGN.md §7): unless the user has set
``ROS_AUTOMATIC_DISCOVERY_RANGE`` themselves, everything the project starts runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``. An *empty* value counts as unset (rcl would read it as
the default range, which sends multicast out of the network interface).

* :func:`apply_ros_defaults` is called by every node entry point and tool before ``rclpy.init``
  (rcl reads the variables at init, from the process environment).
* :func:`ros_environment` builds the environment for child processes (the launcher, tests): the
  full parent environment (the ROS wheels re-exec Python with ``LD_LIBRARY_PATH``; children
  without it fail with ``ImportError: librcl_action.so``) plus the defaults.
* :func:`cleanup_shm` removes the ``/dev/shm/fastrtps_*`` files that killed processes leave
  behind, and only those no live process still holds.

Domain id: the user's ``ROS_DOMAIN_ID`` if set, else :data:`DEFAULT_DOMAIN_ID` (0, the ROS default,
so standard ROS tools on this machine see the stack without configuration).
"""

from __future__ import annotations

import os
from pathlib import Path

DISCOVERY_VAR = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DISCOVERY_DEFAULT = "LOCALHOST"
DOMAIN_VAR = "ROS_DOMAIN_ID"
DEFAULT_DOMAIN_ID = 0
MAX_DOMAIN_ID = 232  # rmw_fastrtps: domain ids 0..232 map to valid UDP ports

SHM_DIR = Path("/dev/shm")
SHM_PATTERNS = ("fastrtps_*", "sem.fastrtps_*")


def _check_domain_id(domain_id) -> int:
    try:
        d = int(domain_id)
    except (TypeError, ValueError):
        raise ValueError(f"ROS domain id must be an integer, got {domain_id!r}") from None
    if not 0 <= d <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS domain id must be in 0..{MAX_DOMAIN_ID}, got {d}")
    return d


def ros_environment(base: dict | None = None, domain_id: int | None = None) -> dict:
    """A copy of ``base`` (default ``os.environ``) with the project's ROS defaults.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` becomes ``LOCALHOST`` unless ``base`` sets it to a non-empty
    value. ``domain_id`` (if given) overrides ``ROS_DOMAIN_ID``.
    """
    env = dict(os.environ if base is None else base)
    if not env.get(DISCOVERY_VAR):
        env[DISCOVERY_VAR] = DISCOVERY_DEFAULT
    if domain_id is not None:
        env[DOMAIN_VAR] = str(_check_domain_id(domain_id))
    return env


def apply_ros_defaults(domain_id: int | None = None) -> None:
    """Set the project's defaults in this process's environment (before ``rclpy.init``).

    The discovery range is only set where the user has not set it; ``domain_id`` (an explicit
    command-line choice) overrides ``ROS_DOMAIN_ID``.
    """
    if not os.environ.get(DISCOVERY_VAR):
        os.environ[DISCOVERY_VAR] = DISCOVERY_DEFAULT
    if domain_id is not None:
        os.environ[DOMAIN_VAR] = str(_check_domain_id(domain_id))


def effective_domain_id(env: dict | None = None) -> int:
    """The domain id a process started with ``env`` joins."""
    env = os.environ if env is None else env
    raw = env.get(DOMAIN_VAR, "")
    return _check_domain_id(raw) if raw.strip() else DEFAULT_DOMAIN_ID


def shm_files() -> set[str]:
    """Names of the Fast DDS shared-memory files currently in ``/dev/shm``."""
    names: set[str] = set()
    for pat in SHM_PATTERNS:
        names.update(p.name for p in SHM_DIR.glob(pat))
    return names


def _shm_in_use() -> set[str]:
    """Names under /dev/shm that some live process has open or mapped."""
    used: set[str] = set()
    prefix = str(SHM_DIR) + "/"
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            for fd in (proc / "fd").iterdir():
                try:
                    target = os.readlink(fd)
                except OSError:
                    continue
                if target.startswith(prefix):
                    used.add(target[len(prefix) :].removesuffix(" (deleted)"))
            with open(proc / "maps", "rb") as fh:
                for line in fh:
                    i = line.find(prefix.encode())
                    if i >= 0:
                        used.add(line[i + len(prefix) :].decode(errors="replace").strip().removesuffix(" (deleted)"))
        except OSError:  # process gone or not ours to read
            continue
    return used


def cleanup_shm(before: set[str] | None = None) -> list[str]:
    """Remove Fast DDS shm files no live process holds; returns the names removed.

    With ``before`` (a :func:`shm_files` snapshot) only files created since are considered, so
    other users' files are never touched.
    """
    candidates = shm_files()
    if before is not None:
        candidates -= set(before)
    if not candidates:
        return []
    used = _shm_in_use()
    removed = []
    for name in sorted(candidates - used):
        try:
            (SHM_DIR / name).unlink()
            removed.append(name)
        except OSError:
            pass
    return removed
