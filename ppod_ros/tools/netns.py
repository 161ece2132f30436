"""Simulated machines on one computer: Linux network namespaces on a private bridge (root only).

Used by the multi-host test (tests/test_multihost.py) and ``bench/multihost.py`` to run parts of
the stack as if on separate machines, so that DDS discovery across hosts (``ppod launch
--discovery subnet|server``) is exercised without ever leaving this computer:

* one namespace per host (``<prefix><name>``) with a loopback and one interface ``eth0`` on the
  private subnet ``10.213.<net>.0/24``; its only routes are that subnet and multicast on ``eth0``
  (what SUBNET discovery sends), so nothing in it can reach a real network;
* one more namespace holding the bridge (``<prefix>br``) that joins every host's veth pair, so the
  root namespace's interfaces and routes are not touched at all;
* :meth:`Hosts.cut` drops a host's link (both ends of its veth down) and :meth:`Hosts.kill` kills
  every process in its namespace (``ip netns pids``); :meth:`Hosts.restore` brings the link back;
* :meth:`Hosts.close` (also on ``with`` exit, on failure, and at interpreter exit) kills every
  process left in the namespaces and deletes them, which deletes their interfaces too.
  :func:`remove_stale` removes what a killed run of this module left behind (namespaces whose
  owner pid, encoded in the prefix, is gone).

Processes run with ``ip netns exec`` and the caller's environment plus ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``:
Fast DDS would otherwise pass data between "hosts" through shared memory (``/dev/shm`` is the
same in every namespace), around the links this harness means to test and cut.
"""

from __future__ import annotations

import atexit
import os
import secrets
import shutil
import signal
import subprocess
import time
from pathlib import Path

PREFIX = "ppodns"  # + owner pid + "_": every namespace this module makes
UDP_ONLY = {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}


class NetnsUnavailable(RuntimeError):
    """Why simulated hosts cannot be made here (not root, no ``ip``, no namespaces allowed)."""


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    cmd = ["ip", *(("-n", ns) if ns else ()), *args]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if check and res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {res.stderr.strip() or res.returncode}")
    return res


def unavailable() -> str | None:
    """``None`` where hosts can be made, else one line saying why not and what is needed."""
    if os.geteuid() != 0:
        return "needs root (network namespaces): run the tests as root, as CI does"
    if shutil.which("ip") is None:
        return "needs `ip` from iproute2: apt-get install iproute2"
    probe = f"{PREFIX}{os.getpid()}_probe"
    steps = (
        ["ip", "netns", "add", probe],
        ["ip", "-n", probe, "link", "add", "p0", "type", "veth", "peer", "name", "p1"],
        ["ip", "-n", probe, "link", "add", "br0", "type", "bridge"],
        ["ip", "netns", "exec", probe, "true"],
    )
    try:
        for cmd in steps:  # everything Hosts does, once
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                return f"cannot make network namespaces here (`{' '.join(cmd[:4])}`: {res.stderr.strip()})"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _namespaces() -> list[str]:
    res = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


def _pids_in(ns: str) -> list[int]:
    res = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
    return [int(p) for p in res.stdout.split() if p.isdigit()]


def _kill_all(ns: str, timeout: float = 5.0) -> None:
    """SIGKILL every process in ``ns`` until none is left (one forked meanwhile is killed too)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pids = _pids_in(ns)
        if not pids:
            return
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.05)


def remove_stale() -> list[str]:
    """Delete the namespaces of runs of this module whose process is gone; returns their names."""
    removed = []
    for ns in _namespaces():
        if not ns.startswith(PREFIX):
            continue
        owner = ns[len(PREFIX) :].split("_", 1)[0]
        if owner.isdigit() and not Path(f"/proc/{owner}").exists():
            _kill_all(ns)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
            removed.append(ns)
    return removed


class Hosts:
    """``Hosts(["a", "b", "c"])``: three hosts at 10.213.<net>.1, .2, .3 on one private bridge."""

    def __init__(self, names: list[str], net: int = 7):
        if not 0 <= net <= 255:
            raise ValueError(f"net must be 0..255, got {net}")
        self.names = list(names)
        self.prefix = f"{PREFIX}{os.getpid()}_{secrets.token_hex(3)}_"  # a reused pid cannot collide
        self.bridge_ns = self.prefix + "br"
        self.addr = {h: f"10.213.{net}.{i + 1}" for i, h in enumerate(self.names)}
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._closed = False

    def ns(self, host: str) -> str:
        return self.prefix + host

    # -- set-up and tear-down ------------------------------------------------------------------
    def __enter__(self) -> Hosts:
        why = unavailable()
        if why:
            raise NetnsUnavailable(why)
        remove_stale()
        atexit.register(self.close)
        try:
            self._make()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add_ns(self, ns: str) -> None:
        subprocess.run(["ip", "netns", "add", ns], check=True, capture_output=True)
        self._made.append(ns)
        _ip("link", "set", "lo", "up", ns=ns)

    def _make(self) -> None:
        self._add_ns(self.bridge_ns)
        _ip("link", "add", "br0", "type", "bridge", ns=self.bridge_ns)
        _ip("link", "set", "br0", "up", ns=self.bridge_ns)
        for i, h in enumerate(self.names):
            ns = self.ns(h)
            self._add_ns(ns)
            # created in the bridge namespace, one end moved into the host: nothing in the root one
            _ip("link", "add", f"p{i}", "type", "veth", "peer", "name", "eth0", "netns", ns, ns=self.bridge_ns)
            _ip("link", "set", f"p{i}", "master", "br0", ns=self.bridge_ns)
            _ip("link", "set", f"p{i}", "up", ns=self.bridge_ns)
            _ip("addr", "add", f"{self.addr[h]}/24", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)
            _ip("link", "set", "eth0", "multicast", "on", ns=ns)
            _ip("route", "add", "224.0.0.0/4", "dev", "eth0", ns=ns)  # SUBNET discovery's multicast

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    p.kill()
        for ns in reversed(self._made):
            _kill_all(ns)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        self._made.clear()

    # -- what a test does to its hosts ---------------------------------------------------------
    def popen(self, host: str, cmd: list[str], env: dict, **kwargs) -> subprocess.Popen:
        """Start ``cmd`` in ``host``'s namespace, in a new session (``os.killpg`` stops it)."""
        full_env = {**env, **UDP_ONLY}
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns(host), *cmd], env=full_env, start_new_session=True, **kwargs
        )
        self.procs.append(proc)
        return proc

    def kill(self, host: str) -> None:
        """``kill -9`` of everything running in ``host`` (a machine that loses power)."""
        _kill_all(self.ns(host))

    def cut(self, host: str) -> None:
        """Drop ``host``'s link: both ends of its veth pair down."""
        i = self.names.index(host)
        _ip("link", "set", f"p{i}", "down", ns=self.bridge_ns)
        _ip("link", "set", "eth0", "down", ns=self.ns(host))

    def restore(self, host: str) -> None:
        i = self.names.index(host)
        _ip("link", "set", "eth0", "up", ns=self.ns(host))
        _ip("route", "replace", "224.0.0.0/4", "dev", "eth0", ns=self.ns(host))
        _ip("link", "set", f"p{i}", "up", ns=self.bridge_ns)

    def routes(self, host: str, family: int = 4) -> list[str]:
        """``host``'s routes of IPv``family`` (4 or 6), every table."""
        out = _ip(f"-{family}", "route", "show", "table", "all", ns=self.ns(host)).stdout
        return [line for line in out.splitlines() if line]
