"""Sims on one simulated machine against two: training frames/s, CPU per machine, the veth hop's latency.

    sudo .venv/bin/python bench/multihost.py                         # one_box_easy_mini, 3 measured updates
    sudo .venv/bin/python bench/multihost.py --updates 5 --config config/test_corridor.yaml

The machines are network namespaces on a private bridge (``ppod_ros/tools/netns.py``; root only),
every process with UDP only, as between real machines. One invocation runs, one after the other:

* ``local``: the stack as ``ppod launch CONFIG`` runs it on one machine (the root namespace,
  LOCALHOST discovery, shared memory), for reference;
* ``one_host``: host A runs replay_node and learner_node, host B the sims of every slot
  (``--nodes sim``), discovery ``--discovery subnet --peers``;
* ``two_hosts``: the same with the sims split, slots 0..n/2-1 on B and the rest on C;
* ``latency``: the lockstep round trip the stack makes every step (an observation image out, an
  action back; ``sensor_msgs/Image`` of the task's size and ``std_msgs/Float64MultiArray``),
  between two processes in one namespace and between two hosts: the difference is what the veth
  hop adds per step.

Frames/s is that of updates 2.. from the learner's history (as in ``bench/arena_throughput.py``);
CPU seconds are per host, summed over its processes (sampled from ``/proc`` every second). On
this machine the hosts share its cores, so more hosts cannot add compute: the numbers that carry
over to real machines are the CPU split (how much of the work moves off the learner's machine)
and the added latency. Run it alone on the machine. Results: printed, and written to
``bench/results/multihost.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from arena_throughput import load, steady_fps  # noqa: E402

from ppod_ros.ros.environment import apply_ros_defaults, ros_environment  # noqa: E402
from ppod_ros.tools import netns  # noqa: E402

DOMAIN_ID = 143
TICK = os.sysconf("SC_CLK_TCK")


def _cpu_of(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


class CpuMeter:
    """CPU seconds per host: the last reading of every process seen in its namespace."""

    def __init__(self, hosts: netns.Hosts | None, names: list[str]):
        self.hosts, self.names = hosts, names
        self.seen: dict[str, dict[int, float]] = {h: {} for h in names}

    def sample(self, root_pids: list[int] | None = None) -> None:
        for h in self.names:
            pids = netns._pids_in(self.hosts.ns(h)) if self.hosts is not None else (root_pids or [])
            for pid in pids:
                c = _cpu_of(pid)
                if c is not None:
                    self.seen[h][pid] = c

    def totals(self) -> dict[str, float]:
        return {h: round(sum(v.values()), 1) for h, v in self.seen.items()}


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        todo.extend(int(k) for k in kids)
    return out


def _launch_cmd(config: str, run_dir: Path, frames: int, extra: list[str]) -> list[str]:
    return [
        *(sys.executable, "-m", "ppod_ros.tools.cli", "launch", config, "--domain-id", str(DOMAIN_ID)),
        *("--run-dir", str(run_dir), "--no-color", "--frames", str(frames)),
        *("--set", "log.tensorboard=false", "--set", "log.checkpoint_every=0"),
        *extra,
    ]


def _finish(run_dir: Path, meter: CpuMeter, la: list[float], wall: float) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    fps, frames, secs = steady_fps(summary["history"])
    cpu = meter.totals()
    return {
        "fps": fps,
        "measured_frames": frames,
        "measured_s": secs,
        "frames": int(summary["frames"]),
        "process_wall_s": wall,
        "cpu_s": cpu,
        "cpu_ms_per_frame": {h: 1000.0 * c / max(int(summary["frames"]), 1) for h, c in cpu.items()},
        "load_avg": la,
    }


def run_layout(layout: str, config: str, num_envs: int, frames: int, tmp: Path, timeout: float) -> dict:
    env = ros_environment(domain_id=DOMAIN_ID)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    run_dir = tmp / layout
    la = load()
    print(f"  [{layout}] load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}", flush=True)
    t0 = time.perf_counter()
    if layout == "local":
        import subprocess

        meter = CpuMeter(None, ["local"])
        with open(tmp / f"{layout}.log", "wb") as fh:
            p = subprocess.Popen(_launch_cmd(config, run_dir, frames, []), cwd=REPO, env=env, stdout=fh, stderr=fh)
            while p.poll() is None and time.perf_counter() - t0 < timeout:
                meter.sample(_descendants(p.pid))
                time.sleep(1.0)
            if p.poll() is None:  # timed out: stop the stack (the launcher stops its nodes)
                p.terminate()
                p.wait(60)
        if p.returncode != 0:
            raise SystemExit(f"{layout} failed; its log: {tmp / f'{layout}.log'}")
        return _finish(run_dir, meter, la, time.perf_counter() - t0)

    names = ["a", "b"] if layout == "one_host" else ["a", "b", "c"]
    with netns.Hosts(names) as hosts:
        meter = CpuMeter(hosts, names)
        half = num_envs // 2
        parts = {"a": ["--nodes", "replay,learner"]}
        if layout == "one_host":
            parts["b"] = ["--nodes", "sim", "--slots", f"0-{num_envs - 1}"]
        else:
            parts["b"] = ["--nodes", "sim", "--slots", f"0-{half - 1}"]
            parts["c"] = ["--nodes", "sim", "--slots", f"{half}-{num_envs - 1}"]
        procs = {}
        for h, part in parts.items():
            peers = ",".join(hosts.addr[o] for o in names if o != h)
            cmd = _launch_cmd(config, tmp / f"{layout}_{h}" if h != "a" else run_dir, frames, part)
            cmd += ["--discovery", "subnet", "--peers", peers]
            fh = open(tmp / f"{layout}_{h}.log", "wb")
            procs[h] = hosts.popen(h, cmd, env, cwd=REPO, stdout=fh, stderr=fh)
        while procs["a"].poll() is None and time.perf_counter() - t0 < timeout:
            meter.sample()
            time.sleep(1.0)
        wall = time.perf_counter() - t0
        if procs["a"].returncode != 0:
            raise SystemExit(f"{layout} failed; host A's log: {tmp / f'{layout}_a.log'}")
    return _finish(run_dir, meter, la, wall)


# -- the lockstep round trip ------------------------------------------------------------------------
def _echo(shape: list[int]) -> None:
    """An observation in, an action out (what the learner does, without the policy)."""
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    apply_ros_defaults()  # the parent's environment decides (SUBNET only inside its namespaces)
    rclpy.init()
    node = rclpy.create_node("mh_echo")
    pub = node.create_publisher(Float64MultiArray, "mh/action", 10)

    def answer(m: Image) -> None:
        pub.publish(Float64MultiArray(data=[float(m.header.stamp.nanosec)]))

    node.create_subscription(Image, "mh/obs", answer, 10)
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.5)


def _ping(shape: list[int], count: int) -> None:
    import numpy as np
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    apply_ros_defaults()
    rclpy.init()
    node = rclpy.create_node("mh_ping")
    got: list[float] = []
    node.create_subscription(Float64MultiArray, "mh/action", lambda m: got.append(m.data[0]), 10)
    pub = node.create_publisher(Image, "mh/obs", 10)
    img = Image(height=shape[0], width=shape[1], encoding="rgb8", step=shape[1] * 3)
    img.data = np.zeros(int(np.prod(shape)), np.uint8).tobytes()
    t_end = time.monotonic() + 30
    while pub.get_subscription_count() == 0 or node.count_publishers("mh/action") == 0:
        rclpy.spin_once(node, timeout_sec=0.1)
        if time.monotonic() > t_end:
            raise SystemExit("ping: no echo discovered")
    rtts = []
    for i in range(count + 20):
        img.header.stamp.nanosec = i
        t0 = time.perf_counter()
        pub.publish(img)
        while not got or got[-1] != i:
            rclpy.spin_once(node, timeout_sec=1.0)
            if time.perf_counter() - t0 > 5.0:
                break
        if i >= 20:  # warm-up left out
            rtts.append(time.perf_counter() - t0)
    print(json.dumps({"rtt_ms": [1000.0 * r for r in rtts]}), flush=True)


def latency(shape: list[int], count: int, tmp: Path) -> dict:
    import subprocess

    env = ros_environment(domain_id=DOMAIN_ID)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # only for processes in the namespaces made below
    me = [sys.executable, str(Path(__file__).resolve())]
    out = {}
    with netns.Hosts(["a", "b"]) as hosts:
        for name, echo_host in (("same_host", "a"), ("across_hosts", "b")):
            e = dict(env, ROS_STATIC_PEERS=hosts.addr["a" if echo_host == "b" else "b"])
            echo = hosts.popen(echo_host, [*me, "--echo", json.dumps(shape)], e, stdout=subprocess.DEVNULL)
            ping_cmd = [*me, "--ping", json.dumps(shape), "--count", str(count)]
            ping = hosts.popen("a", ping_cmd, e, stdout=subprocess.PIPE)
            text, _ = ping.communicate(timeout=120)
            echo.kill()
            echo.wait()
            rtt = json.loads(text.decode().strip().splitlines()[-1])["rtt_ms"]
            out[name] = {
                "median_rtt_ms": statistics.median(rtt),
                "p90_rtt_ms": sorted(rtt)[int(0.9 * len(rtt))],
                "n": len(rtt),
            }
            print(f"  [latency {name}] median round trip {out[name]['median_rtt_ms']:.3f} ms", flush=True)
    out["added_per_step_ms"] = out["across_hosts"]["median_rtt_ms"] - out["same_host"]["median_rtt_ms"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/one_box_easy_mini.yaml")
    ap.add_argument("--updates", type=int, default=3, help="measured updates (one more runs first)")
    ap.add_argument("--layouts", nargs="+", default=["local", "one_host", "two_hosts"])
    ap.add_argument("--count", type=int, default=300, help="round trips per latency measurement")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per training run")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "multihost.json"))
    ap.add_argument("--echo", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--ping", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo is not None:
        _echo(json.loads(args.echo))
        return 0
    if args.ping is not None:
        _ping(json.loads(args.ping), args.count)
        return 0
    why = netns.unavailable()
    if why:
        print(f"bench/multihost.py: {why}", file=sys.stderr)
        return 2
    from ppod_ros.core.config import load_config
    from ppod_ros.experiment import build

    cfg = load_config(REPO / args.config)
    shape = list(build(cfg, seed=False).obs_space.shape)
    per_update = cfg.num_envs * cfg.ppo.num_steps
    frames = per_update * (args.updates + 1)
    result = {
        "config": args.config,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "frames": frames,
        "load_avg_start": load(),
        "layouts": {},
    }
    with tempfile.TemporaryDirectory(prefix="ppod_multihost_") as tmp:
        for layout in args.layouts:
            row = run_layout(layout, str(REPO / args.config), cfg.num_envs, frames, Path(tmp), args.timeout)
            result["layouts"][layout] = row
            print(f"  [{layout}] {row['fps']:.0f} frames/s; CPU-s per host {row['cpu_s']}", flush=True)
        result["latency"] = latency(shape[-3:] if len(shape) >= 3 else [64, 64, 3], args.count, Path(tmp))
    lay = result["layouts"]
    if "one_host" in lay and "two_hosts" in lay:
        result["two_over_one"] = lay["two_hosts"]["fps"] / lay["one_host"]["fps"]
        one = lay["one_host"]["cpu_s"]
        total = sum(one.values())
        result["sim_cpu_share"] = one["b"] / total  # of all CPU, what moved to the sims' host
        # real machines: the learner's host keeps only its own share of the work per frame; with the
        # sims elsewhere its frames/s can rise by at most the inverse of that share (cores permitting)
        result["predicted_speedup_bound"] = total / one["a"]
    result["load_avg_end"] = load()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "layouts"}, indent=1))
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
