"""Shared fixtures. The ROS ones (``ros_domain``, ``ros_env``, ``ros_node``, ``node_procs``) are only
set up by the tests that ask for them; rclpy is imported lazily so other tests never touch it.

Every ROS test runs on its own ``ROS_DOMAIN_ID`` in 100..200 (a lock file per id keeps concurrent
test runs apart) with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and removes the
``/dev/shm/fastrtps_*`` files its processes leave behind.
"""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOMAIN_RANGE = range(100, 201)


@pytest.fixture
def ros_domain(request):
    """A private ROS domain id, hashed from the test id; held (flock) for the whole test."""
    pytest.importorskip("rclpy")
    start = zlib.crc32(request.node.nodeid.encode()) % len(DOMAIN_RANGE)
    for i in range(len(DOMAIN_RANGE)):
        d = DOMAIN_RANGE[(start + i) % len(DOMAIN_RANGE)]
        fh = open(f"/tmp/ppod_ros_test_domain_{d}.lock", "w")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        try:
            yield d
        finally:
            fh.close()
        return
    pytest.skip("no free ROS domain id in 100..200")


@pytest.fixture
def ros_env(ros_domain, monkeypatch):
    """Environment for node processes (and this process) on the test's domain; cleans shm after."""
    from ppod_ros.ros.environment import cleanup_shm, ros_environment, shm_files

    before = shm_files()
    env = ros_environment(domain_id=ros_domain)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.pop("RCUTILS_COLORIZED_OUTPUT", None)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(ros_domain))
    if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    # tests stay on this machine whatever the shell exports (the multi-host test widens discovery
    # only inside its own network namespaces)
    for var in ("ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER"):
        env.pop(var, None)
        monkeypatch.delenv(var, raising=False)
    if env["ROS_AUTOMATIC_DISCOVERY_RANGE"].upper() not in ("LOCALHOST", "OFF"):
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    yield env
    cleanup_shm(before)


class NodeProc:
    """A node (or any command) started as its own process, output in a log file."""

    def __init__(self, cmd: list[str], env: dict, log: Path, cwd: Path | None = None):
        self.cmd = cmd
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen(
            cmd,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=cwd,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout: float, since: int = 0) -> str:
        """Wait until ``text`` is in the output (from character ``since`` on: what came after a mark,
        e.g. ``len(proc.output())`` taken before an event); returns the whole output."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            out = self.output()
            if text in out[since:]:
                return out
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        out = self.output()
        if text not in out[since:]:
            raise AssertionError(
                f"'{text}' not in the output of {' '.join(self.cmd[:4])} within {timeout} s "
                f"(exit code {self.proc.poll()}):\n{out[-4000:]}"
            )
        return out

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        code = self.proc.wait()
        if self._log.closed:
            return code
        try:  # anything the process left in its group
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self._log.close()
        return code


@pytest.fixture
def node_procs(ros_env, tmp_path):
    """``start(module_or_cmd, *ros_args)`` starts a node process; all are stopped at teardown."""
    procs: list[NodeProc] = []

    def start(target, *args, name: str | None = None, ros_args: bool = True) -> NodeProc:
        if isinstance(target, str):
            cmd = [sys.executable, "-m", target]
            if ros_args and args:
                cmd.append("--ros-args")
        else:
            cmd = list(target)
        cmd += [str(a) for a in args]
        label = name or (target if isinstance(target, str) else Path(target[0]).name)
        p = NodeProc(cmd, ros_env, tmp_path / f"{label.replace('.', '_')}_{len(procs)}.log", cwd=tmp_path)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop(timeout=5.0)


def ppod_launch(node_procs, config, ros_domain, run_dir, *args, sets=()):
    """``ppod launch CONFIG`` on the test's domain into ``run_dir``: ``--set`` for each of ``sets``,
    then ``args`` (which win over ``sets``), started with ``node_procs`` (stopped at teardown)."""
    cmd = [sys.executable, "-m", "ppod_ros.tools.cli", "launch", str(config), "--domain-id", str(ros_domain)]
    cmd += ["--run-dir", str(run_dir), "--no-color", *(a for s in sets for a in ("--set", s)), *args]
    return node_procs(cmd, name="launch", ros_args=False)


def poll_until(predicate, timeout: float, what, procs=(), idle=lambda: time.sleep(0.2)):
    """Call ``idle()`` until ``predicate()`` is truthy and return it; fail the test with ``what`` (a
    string or a callable giving one) after ``timeout``, or at once if one of ``procs`` (NodeProc)
    has exited, with the output of the processes that died."""
    deadline = time.monotonic() + timeout
    while True:
        r = predicate()
        if r:
            return r
        dead = [p for p in procs if not p.alive()]
        if dead or time.monotonic() > deadline:
            text = what() if callable(what) else what
            if dead:
                logs = "\n".join(
                    f"--- {' '.join(p.cmd[1:3])} exited with {p.proc.poll()}:\n{p.output()[-3000:]}" for p in dead
                )
                raise AssertionError(f"a process died while waiting for {text}\n{logs}")
            raise AssertionError(f"timed out after {timeout} s waiting for {text}")
        idle()


class RosHelper:
    """An rclpy node in the test process on the test's domain, with condition waits."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"test_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

    def wait(self, predicate, timeout: float, what, procs=()):
        """Spin until ``predicate()`` is truthy (see :func:`poll_until`)."""
        return poll_until(predicate, timeout, what, procs, idle=lambda: self.executor.spin_once(timeout_sec=0.05))

    def call(self, client, request, timeout: float = 10.0):
        assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
        fut = client.call_async(request)
        self.wait(fut.done, timeout, f"an answer from {client.srv_name}")
        return fut.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros_node(ros_env, ros_domain):
    h = RosHelper(ros_domain)
    yield h
    h.close()


def load_bench(name: str):
    """``bench/<name>.py`` as a module (the bench scripts are not a package)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
