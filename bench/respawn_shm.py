"""Does a node killed -9 and restarted hear its peers again? Fast DDS's shared memory, as it is and
with the dead process's port held (an experiment, not in the project's nodes).

Two processes stand in for the sim and the learner: a *source* publishes one step per slot on
``--slots`` topics and the next as soon as the *sink* answers it (lockstep, as the sim does; a step
without an answer is re-published after 1 s), so the sink's shared-memory listener is kept busy.
The sink is killed with SIGKILL at a random point 0.3-2 s after it first heard a step, and started
again ``--respawn-delay`` s later, as ``ppod launch --respawn`` does. A round counts as *deaf* when
the new sink hears no step within ``--deaf-after`` s; the source is then restarted (it would stay
deaf to every later sink on that port), so the rounds are independent.

Modes: ``reuse`` (Fast DDS as it is: the new sink takes the lowest free port, the dead one's) and
``hold`` (before ``rclpy.init`` source and sink flock the lock file of every abandoned unicast
port of the domain, so that Fast DDS moves on to the next port: :func:`hold_dead_ports`). Both run
with the project's LOCALHOST discovery, where rmw_fastrtps always adds shared memory
(docs/ros.md, Troubleshooting). Run it alone on the machine.

    .venv/bin/python bench/respawn_shm.py                # -> bench/results/respawn_shm.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ppod_ros.ros.environment import (  # noqa: E402
    SHM_DIR,
    apply_ros_defaults,
    cleanup_shm,
    effective_domain_id,
    ros_environment,
    shm_files,
)

HEARD = "SINK-HEARD-A-STEP"
PORT_BASE, DOMAIN_GAIN = 7400, 250  # RTPS port numbers: a domain's are PORT_BASE + DOMAIN_GAIN * id + 0..249
_held: list[int] = []  # the open, locked descriptors (for the life of the process)


def hold_dead_ports() -> list[int]:
    """flock the lock file of every unicast shared-memory port of this domain that no process holds
    (``fastrtps_port<N>_el``), for the life of the process; returns the ports held. Fast DDS takes a
    port only if it can lock that file itself, which a second open file cannot."""
    import fcntl

    low = PORT_BASE + DOMAIN_GAIN * effective_domain_id()
    ports = []
    for path in sorted(SHM_DIR.glob("fastrtps_port*_el")):
        digits = path.name.removeprefix("fastrtps_port").removesuffix("_el")
        if not digits.isdigit() or not low <= int(digits) < low + DOMAIN_GAIN:
            continue
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # its owner is alive
            os.close(fd)
            continue
        _held.append(fd)
        ports.append(int(digits))
    return ports


def _mapped_ports() -> list[str]:
    with open(f"/proc/{os.getpid()}/maps") as fh:
        return sorted({line.split()[-1].rsplit("/", 1)[-1] for line in fh if "fastrtps_port" in line})


def _role(role: str, slots: int, size: int, hold: bool) -> None:
    if hold:
        hold_dead_ports()
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from ppod_ros.ros.topics import qos

    apply_ros_defaults()
    rclpy.init()
    node = Node(f"respawn_{role}")
    q = qos("training")
    if role == "source":
        pubs = [node.create_publisher(Float64MultiArray, f"/respawn_bench/slot{k}/obs", q) for k in range(slots)]
        seq = [0] * slots
        sent = [0.0] * slots
        msg = Float64MultiArray()
        msg.data = [0.0] * size

        def publish(k: int) -> None:
            msg.data[0] = float(seq[k])
            pubs[k].publish(msg)
            sent[k] = time.monotonic()

        def on_action(k: int, m) -> None:
            if m.data and int(m.data[0]) == seq[k]:
                seq[k] += 1
                publish(k)

        for k in range(slots):
            node.create_subscription(
                Float64MultiArray, f"/respawn_bench/slot{k}/action", lambda m, k=k: on_action(k, m), q
            )

        def resend() -> None:
            now = time.monotonic()
            for k in range(slots):
                if now - sent[k] > 1.0:
                    publish(k)

        node.create_timer(0.25, resend)
    else:
        pubs = [node.create_publisher(Float64MultiArray, f"/respawn_bench/slot{k}/action", q) for k in range(slots)]
        heard = [False]

        def on_obs(k: int, m) -> None:
            if not heard[0]:
                heard[0] = True
                print(HEARD, " ".join(_mapped_ports()), flush=True)
            pubs[k].publish(Float64MultiArray(data=[m.data[0]]))

        for k in range(slots):
            node.create_subscription(Float64MultiArray, f"/respawn_bench/slot{k}/obs", lambda m, k=k: on_obs(k, m), q)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass


def _start(role: str, env: dict, args, log: Path, hold: bool = False) -> subprocess.Popen:
    cmd = [sys.executable, __file__, "--role", role, "--slots", str(args.slots), "--size", str(args.size)]
    with log.open("w") as fh:  # the child has its own copy of the descriptor
        return subprocess.Popen(cmd + (["--hold"] if hold else []), env=env, stdout=fh, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_heard(log: Path, timeout: float) -> tuple[float, str] | None:
    """Seconds until the sink heard its first step, and the shared-memory ports it had mapped then."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for line in log.read_text().splitlines():
            if line.startswith(HEARD):
                return time.monotonic() - t0, line[len(HEARD) :].strip()
        time.sleep(0.02)
    return None


def run_mode(mode: str, args, rng: random.Random, tmp: Path) -> dict:
    hold = mode == "hold"
    env = ros_environment(domain_id=args.domain_id)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    source = _start("source", env, args, tmp / f"{mode}_source.log", hold)
    sink = _start("sink", env, args, tmp / f"{mode}_sink_first.log", hold)
    if _wait_heard(tmp / f"{mode}_sink_first.log", 30) is None:
        raise SystemExit(f"{mode}: the first sink heard nothing in 30 s (is DDS working here?)")
    latencies, deaf_rounds, ports = [], [], []
    for i in range(args.rounds):
        time.sleep(rng.uniform(0.3, 2.0))
        sink.send_signal(signal.SIGKILL)
        sink.wait()
        time.sleep(args.respawn_delay)
        log = tmp / f"{mode}_sink_{i}.log"
        sink = _start("sink", env, args, log, hold)
        heard = _wait_heard(log, args.deaf_after)
        if heard is None:
            deaf_rounds.append(i)
            print(f"  {mode} round {i + 1}: deaf ({args.deaf_after:g} s without a step); source restarted", flush=True)
            _stop(sink)
            _stop(source)
            source = _start("source", env, args, tmp / f"{mode}_source_{i}.log", hold)
            log = tmp / f"{mode}_sink_{i}_fresh.log"
            sink = _start("sink", env, args, log, hold)
            if _wait_heard(log, 30) is None:
                raise SystemExit(f"{mode}: a fresh source and sink heard nothing in 30 s")
        else:
            latencies.append(heard[0])
            ports.append(heard[1])
            print(f"  {mode} round {i + 1}: heard after {heard[0]:.2f} s (ports {heard[1]})", flush=True)
    _stop(sink)
    _stop(source)
    return {
        "mode": mode,
        "rounds": args.rounds,
        "deaf": len(deaf_rounds),
        "deaf_rounds": deaf_rounds,
        "heard_after_s_median": statistics.median(latencies) if latencies else None,
        "heard_after_s_max": max(latencies) if latencies else None,
        "sink_ports_when_heard": ports,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=("source", "sink"), help=argparse.SUPPRESS)
    ap.add_argument("--hold", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--modes", nargs="+", default=["reuse", "hold"], choices=["reuse", "hold"])
    ap.add_argument("--rounds", type=int, default=30, help="kill -9 and respawn this many times per mode")
    ap.add_argument("--slots", type=int, default=8)
    ap.add_argument("--size", type=int, default=1500, help="float64s per step message")
    ap.add_argument("--respawn-delay", type=float, default=0.5)
    ap.add_argument("--deaf-after", type=float, default=15.0)
    ap.add_argument("--domain-id", type=int, default=97)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "respawn_shm.json"))
    args = ap.parse_args()
    if args.role:
        _role(args.role, args.slots, args.size, args.hold)
        return
    rng = random.Random(args.seed)
    before = shm_files()
    load = os.getloadavg()
    print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            results.append(run_mode(mode, args, rng, Path(tmp)))
            r = results[-1]
            print(
                f"{mode}: {r['deaf']} of {r['rounds']} respawned sinks deaf; "
                f"the others heard after {r['heard_after_s_median']} s (median)",
                flush=True,
            )
    cleanup_shm(before)
    out = {
        "command": " ".join(["bench/respawn_shm.py", *sys.argv[1:]]),
        "load_average_start": load,
        "load_average_end": os.getloadavg(),
        "fastdds": _fastdds_version(),
        "slots": args.slots,
        "message_floats": args.size,
        "respawn_delay_s": args.respawn_delay,
        "deaf_after_s": args.deaf_after,
        "seed": args.seed,
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"-> {args.out}")


def _fastdds_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ros-fastrtps")
    except PackageNotFoundError:
        return "unknown"


if __name__ == "__main__":
    main()
