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

Across machines (``ppod launch --discovery``, docs/multihost.md), :func:`discovery_environment`
widens discovery only when asked, in one of two ways ROS 2 and Fast DDS support:

* ``subnet``: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (multicast on the local networks), plus
  ``ROS_STATIC_PEERS`` (unicast addresses, ``;``-separated) for machines multicast does not reach;
* ``server``: a Fast DDS Discovery Server (``fast-discovery-server``, shipped in the venv) at
  ``ROS_DISCOVERY_SERVER=HOST:PORT``: every participant talks only to it, no multicast at all.
"""

from __future__ import annotations

import os
from pathlib import Path

DISCOVERY_VAR = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DISCOVERY_DEFAULT = "LOCALHOST"
STATIC_PEERS_VAR = "ROS_STATIC_PEERS"
SERVER_VAR = "ROS_DISCOVERY_SERVER"
NARROW_RANGES = ("LOCALHOST", "OFF")  # what ppod launch accepts from the environment without --discovery
DISCOVERY_MODES = ("local", "subnet", "server")
DEFAULT_SERVER_PORT = 11811  # Fast DDS's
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


def discovery_environment(env: dict, mode: str, peers: list[str] | None = None, server: str | None = None) -> dict:
    """``env`` (from :func:`ros_environment`) set for discovery ``mode``; ``ValueError`` says what is wrong.

    * ``local`` keeps discovery on this machine and refuses an environment that would widen it
      (a ``ROS_AUTOMATIC_DISCOVERY_RANGE`` other than LOCALHOST/OFF, ``ROS_STATIC_PEERS`` or
      ``ROS_DISCOVERY_SERVER``): widening is asked for with ``--discovery``, never inherited by
      accident;
    * ``subnet`` sets the range to SUBNET and ``ROS_STATIC_PEERS`` to ``peers`` (if given);
    * ``server`` sets ``ROS_DISCOVERY_SERVER`` to ``server`` (``HOST[:PORT]``, else the
      environment's) and the range to SUBNET (LOCALHOST would bind Fast DDS to the loopback, where
      the server on another machine cannot be reached).
    """
    env = dict(env)
    if mode not in DISCOVERY_MODES:
        raise ValueError(f"--discovery must be one of {', '.join(DISCOVERY_MODES)}, got {mode!r}")
    if mode == "local":
        wide = [
            f"{k}={env[k]}"
            for k in (DISCOVERY_VAR, STATIC_PEERS_VAR, SERVER_VAR)
            if env.get(k) and not (k == DISCOVERY_VAR and env[k].upper() in NARROW_RANGES)
        ]
        if peers or server:
            wide.append("--peers/--discovery-server")
        if wide:
            raise ValueError(
                f"{', '.join(wide)} would widen DDS discovery beyond this machine; pass --discovery subnet "
                "(or --discovery server) to do that on purpose, or unset it (docs/multihost.md)"
            )
        return env
    env[DISCOVERY_VAR] = "SUBNET"
    if mode == "subnet":
        if server:
            raise ValueError("--discovery-server goes with --discovery server")
        env.pop(SERVER_VAR, None)
        if peers:
            env[STATIC_PEERS_VAR] = ";".join(peers)
        return env
    if peers:
        raise ValueError("--peers goes with --discovery subnet (a discovery server replaces them)")
    env.pop(STATIC_PEERS_VAR, None)
    address = server or env.get(SERVER_VAR, "")
    if not address:
        raise ValueError("--discovery server needs the server's address: --discovery-server HOST[:PORT]")
    env[SERVER_VAR] = server_address(address)
    return env


def server_address(text: str) -> str:
    """``'10.0.0.1'`` -> ``'10.0.0.1:11811'``; one server only (``ValueError`` otherwise)."""
    text = text.strip()
    if ";" in text or not text:
        raise ValueError(f"one discovery server address HOST[:PORT] is supported, got {text!r}")
    if text.count(":") > 1 or text.startswith("["):
        raise ValueError(f"an IPv6 discovery server address is not supported, got {text!r}: use IPv4 or a host name")
    host, sep, port = text.rpartition(":") if ":" in text else (text, "", "")
    if not sep:
        return f"{text}:{DEFAULT_SERVER_PORT}"
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"discovery server address must be HOST[:PORT], got {text!r}")
    return f"{host}:{port}"


def describe_discovery(env: dict) -> str:
    """One line for the launcher's start message."""
    if env.get(SERVER_VAR):
        return f"discovery server {env[SERVER_VAR]}"
    text = f"{DISCOVERY_VAR}={env.get(DISCOVERY_VAR, '')}"
    if env.get(STATIC_PEERS_VAR):
        text += f", {STATIC_PEERS_VAR}={env[STATIC_PEERS_VAR]}"
    return text


def library_path(env: dict) -> str:
    """``LD_LIBRARY_PATH`` for the ROS wheels' native programs (``fast-discovery-server``): what the
    wheels' bootstrapper gives Python processes, ``<venv>/lib`` and ``site-packages/ros_*.libs``."""
    import sys
    import sysconfig

    parts = [str(Path(sys.prefix) / "lib")]
    parts += sorted(str(p) for p in Path(sysconfig.get_paths()["purelib"]).glob("ros_*.libs") if p.is_dir())
    parts += [p for p in env.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p and p not in parts]
    return os.pathsep.join(parts)
