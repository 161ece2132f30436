"""The cost of ROS: the same training run in one process and through the ROS 2 stack, side by side.

    .venv/bin/python bench/ros_overhead.py                                  # test_corridor, 20k frames
    .venv/bin/python bench/ros_overhead.py --config config/cartpole.yaml --frames 30000
    .venv/bin/python bench/ros_overhead.py --no-training                    # ping-pong only

One invocation runs, under the same machine conditions:

1. **in-process**: ``ppod train CONFIG`` (the core objects wired together, no DDS);
2. **ROS**: ``ppod launch CONFIG`` (sim_node, replay_node, learner_node as three processes on DDS
   over loopback), same config, seed and frame budget;
3. **lockstep ping-pong** (unless ``--no-pingpong``): ``sim_node`` hosting 1 and 8 slots of the
   configured env against a minimal responder that answers every step at once (no learner; it
   calls the reset service when an episode ends), and the bare rclpy round trip
   (Float64MultiArray echo between two processes, rclpy's SingleThreadedExecutor) for reference.
   ``PPOD_ROS_EXECUTOR=rclpy`` runs the nodes and the responder on rclpy's executor instead of
   the project's lean one, for comparison.

Training throughput is frames / wall-clock seconds from the first step to the frame budget
(start-up, imports and DDS discovery excluded in both); CPU seconds are those of all processes of
each run, start-up included (``getrusage(RUSAGE_CHILDREN)``), which is robust to other load on the
machine. Both runs use ``torch_threads = 1`` (set ``--set torch_threads=N`` to change) so that they
compare the same compute. Results are printed and saved to ``bench/results/ros_overhead.json``
together with the load average (a loaded machine lowers both numbers, ROS more: it needs three
processes scheduled per step).

The stack runs on ``--domain-id`` (default: ``$ROS_DOMAIN_ID`` if set, else 142, so that it never
meets a stack running on the default domain), with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
unless set.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ppod_ros.core.sessions.pairing import StepPairer  # noqa: E402
from ppod_ros.ros.environment import apply_ros_defaults, ros_environment  # noqa: E402


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str], env: dict, log: Path, timeout: float) -> tuple[int, float, float]:
    cpu0, t0 = _children_cpu(), time.monotonic()
    with open(log, "wb") as fh:
        try:
            code = subprocess.run(
                cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout, cwd=REPO
            ).returncode
        except subprocess.TimeoutExpired:
            code = -1
    return code, time.monotonic() - t0, _children_cpu() - cpu0


def training(args, env: dict, tmp: Path) -> dict:
    common = ["--set", "log.tensorboard=false", "--set", f"seed={args.seed}", "--set", f"total_frames={args.frames}"]
    if not any(s.startswith("torch_threads=") for s in args.overrides):
        common += ["--set", "torch_threads=1"]
    for s in args.overrides:
        common += ["--set", s]
    out = {}
    runs = {
        "in_process": [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "train",
            args.config,
            "--run-dir",
            str(tmp / "inproc"),
            "--no-progress",
            *common,
        ],
        "ros": [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "launch",
            args.config,
            "--run-dir",
            str(tmp / "ros"),
            "--domain-id",
            str(args.domain_id),
            "--no-color",
            *common,
        ],
    }
    for name, cmd in runs.items():
        print(f"[{name}] {' '.join(cmd[3:])}", flush=True)
        code, wall, cpu = _run(cmd, env, tmp / f"{name}.log", args.timeout)
        summary_path = tmp / ("inproc" if name == "in_process" else "ros") / "summary.json"
        if code != 0 or not summary_path.exists():
            tail = (tmp / f"{name}.log").read_text(errors="replace")[-3000:]
            raise SystemExit(f"{name} run failed (exit code {code}):\n{tail}")
        s = json.loads(summary_path.read_text())
        frames = int(s.get("frames", 0))
        row = {
            "frames": frames,
            "train_wall_s": float(s["wall_s"]),
            "fps": frames / float(s["wall_s"]),
            "process_wall_s": wall,
            "cpu_s": cpu,
            "cpu_ms_per_frame": 1000.0 * cpu / max(frames, 1),
            "success_rate": s.get("success_rate", s.get("replay/success_rate")),
        }
        out[name] = row
        print(
            f"[{name}] {row['fps']:.0f} frames/s ({frames} frames in {row['train_wall_s']:.1f} s), "
            f"{row['cpu_s']:.1f} CPU-s, success {row['success_rate']}",
            flush=True,
        )
    out["ratio_fps"] = out["ros"]["fps"] / out["in_process"]["fps"]
    out["ratio_cpu"] = out["ros"]["cpu_s"] / out["in_process"]["cpu_s"]
    return out


# --- ping-pong ---------------------------------------------------------------------------------
def pingpong(args, env: dict, tmp: Path) -> dict:
    apply_ros_defaults(args.domain_id)
    import numpy as np
    import rclpy
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from ppod_ros.core.config import load_config
    from ppod_ros.core.protocol import ActionMsg
    from ppod_ros.experiment import make_env
    from ppod_ros.ros import codecs as rc
    from ppod_ros.ros.executor import make_executor
    from ppod_ros.ros.topics import qos, quiet_events, slot_topic

    cfg = load_config(args.config, args.overrides)
    probe = make_env(cfg)  # the configured env's spaces (made once and closed)
    try:
        obs_space, action_space = probe.observation_space, probe.action_space
    finally:
        probe.close()
    codec = rc.ObsCodec.from_space(obs_space)
    results = {}
    rclpy.init(domain_id=args.domain_id)
    try:
        for n_slots in (1, 8):
            sim = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "sim_node.node",
                    "--ros-args",
                    "-p",
                    f"env_id:={cfg.env_id}",
                    "-p",
                    f"num_envs:={n_slots}",
                    "-p",
                    "ros.resend_timeout:=0.0",
                ],
                env=env,
                stdout=open(tmp / f"pingpong_sim_{n_slots}.log", "wb"),
                stderr=subprocess.STDOUT,
            )
            node = rclpy.create_node(f"pingpong_{n_slots}")
            ex = make_executor()
            ex.add_node(node)
            pairer = StepPairer()
            count = [0]
            pubs, subs, clients = {}, [], []
            pending_reset = set()

            def handle(k, s):
                if s is None:
                    return
                count[0] += 1
                if s.done:
                    pending_reset.add(k)
                    return
                a = action_space.sample()
                pubs[k].publish(
                    rc.encode_action(ActionMsg(s.episode, s.t, np.atleast_1d(np.asarray(a, dtype=float)), -1.0, 0.0))
                )

            for k in range(n_slots):
                pubs[k] = node.create_publisher(
                    Float64MultiArray,
                    slot_topic("env", k, "action"),
                    qos("training"),
                    event_callbacks=quiet_events("pub"),
                )
                subs.append(
                    node.create_subscription(
                        codec.msg_type,
                        slot_topic("env", k, codec.kind),
                        lambda m, k=k: handle(k, pairer.add_obs(k, *codec.decode(m))),
                        qos("training"),
                        event_callbacks=quiet_events("sub"),
                    )
                )
                subs.append(
                    node.create_subscription(
                        Float64MultiArray,
                        slot_topic("env", k, "step"),
                        lambda m, k=k: handle(k, pairer.add_record(k, rc.decode_step(m))),
                        qos("training"),
                        event_callbacks=quiet_events("sub"),
                    )
                )
                clients.append(node.create_client(Trigger, slot_topic("env", k, "reset")))
            try:
                for c in clients:
                    if not c.wait_for_service(timeout_sec=60):
                        raise SystemExit("ping-pong: sim_node's reset service did not appear")
                deadline = time.monotonic() + 30
                while not (
                    all(p.get_subscription_count() for p in pubs.values())
                    and all(s.get_publisher_count() for s in subs)
                ):
                    if time.monotonic() > deadline:
                        raise SystemExit("ping-pong: topics did not match within 30 s")
                    ex.spin_once(timeout_sec=0.05)
                futs = {}

                def start(k):
                    futs[k] = clients[k].call_async(Trigger.Request())

                for k in range(n_slots):
                    start(k)
                t0 = time.perf_counter()
                c0 = count[0]
                while time.perf_counter() - t0 < args.pingpong_seconds:
                    ex.spin_once(timeout_sec=0.05)
                    while pending_reset:  # the responder plays the replay node's part too
                        start(pending_reset.pop())
                dt = time.perf_counter() - t0
                rate = (count[0] - c0) / dt
            finally:
                ex.shutdown()
                node.destroy_node()
                sim.send_signal(2)
                try:
                    sim.wait(20)
                except subprocess.TimeoutExpired:  # never leave a node spinning behind a benchmark
                    sim.kill()
                    sim.wait()
            results[f"sim_{n_slots}_slots_steps_per_s"] = rate
            print(f"[ping-pong] sim_node, {n_slots} slot(s): {rate:.0f} lockstep steps/s", flush=True)
        results["raw_round_trips_per_s"] = _raw_pingpong(args, env)
        print(
            f"[ping-pong] bare rclpy echo between two processes: {results['raw_round_trips_per_s']:.0f} round trips/s"
        )
    finally:
        rclpy.try_shutdown()
    return results


_ECHO = r"""
import sys, rclpy
from ppod_ros.ros.environment import apply_ros_defaults
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
apply_ros_defaults()
rclpy.init()
n = rclpy.create_node('echo')
q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
pub = n.create_publisher(Float64MultiArray, '/bench_pong', q)
sub = n.create_subscription(Float64MultiArray, '/bench_ping', lambda m: pub.publish(m), q)
ex = SingleThreadedExecutor(); ex.add_node(n)
try:
    while rclpy.ok():
        ex.spin_once()
except Exception:
    pass
"""


def _raw_pingpong(args, env: dict) -> float:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    echo = subprocess.Popen(
        [sys.executable, "-c", _ECHO], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    node = rclpy.create_node("bench_ping")
    q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    count = [0]
    pub = node.create_publisher(Float64MultiArray, "/bench_ping", q)

    def back(m):
        count[0] += 1
        pub.publish(m)

    sub = node.create_subscription(Float64MultiArray, "/bench_pong", back, q)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        deadline = time.monotonic() + 30
        while not (pub.get_subscription_count() and sub.get_publisher_count()):
            if time.monotonic() > deadline:
                raise SystemExit("raw ping-pong: echo process did not match")
            ex.spin_once(timeout_sec=0.05)
        m = Float64MultiArray()
        m.data = [1.0] * 16
        pub.publish(m)
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < args.pingpong_seconds:
            ex.spin_once(timeout_sec=0.1)
        return count[0] / (time.perf_counter() - t0)
    finally:
        ex.shutdown()
        node.destroy_node()
        echo.send_signal(2)
        try:
            echo.wait(10)
        except subprocess.TimeoutExpired:
            echo.kill()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="config/test_corridor.yaml")
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="GROUP.KEY=VALUE")
    ap.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID") or 142))
    ap.add_argument("--pingpong-seconds", type=float, default=5.0)
    ap.add_argument("--no-pingpong", action="store_true")
    ap.add_argument("--no-training", action="store_true")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per training run (seconds)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "ros_overhead.json"))
    args = ap.parse_args(argv)
    env = ros_environment(domain_id=args.domain_id)
    env["PYTHONUNBUFFERED"] = "1"
    result = {
        "config": args.config,
        "frames": args.frames,
        "seed": args.seed,
        "overrides": args.overrides,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "loadavg_before": os.getloadavg(),
        },
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    with tempfile.TemporaryDirectory(prefix="ppod_ros_overhead_") as d:
        tmp = Path(d)
        if not args.no_training:
            result["training"] = training(args, env, tmp)
            t = result["training"]
            print(f"ROS / in-process: {t['ratio_fps']:.2f}x the frames/s, {t['ratio_cpu']:.2f}x the CPU-s")
        if not args.no_pingpong:
            result["pingpong"] = pingpong(args, env, tmp)
    result["machine"]["loadavg_after"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"saved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
