"""kill -9 against a training stack, node by node, and what each kill cost.

    .venv/bin/python bench/faults.py                       # corridor and sparse LunarLander, 5 tries per node
    .venv/bin/python bench/faults.py --tasks corridor --tries 2

For each task one ``ppod launch CONFIG --respawn`` trains on a private domain (LOCALHOST discovery)
while this script, subscribed to ``/diagnostics``, kills sim_node, replay_node and learner_node in
turn with SIGKILL at random points (``--tries`` each; a replay_node try and a learner_node try of
every two are aimed at a save: the kill comes the moment a temporary file of the replay store or
the checkpoint appears). Per try it records:

* ``survived``: the launcher respawned the node and the node is back in service within 60 s
  (sim_node: it steps again; learner_node: it takes steps again; replay_node: every slot runs an
  episode again, live or replayed);
* ``stall_s``: from the respawned node's first ``/diagnostics`` (it is up and spinning) to back in
  service; ``downtime_s``: from the kill to back in service (``ros.respawn_delay`` and the
  process start-up included);
* ``lost_successes``: successes the replay node had reported (``dr_added``) before the kill that
  the restarted node does not have.

At the end the stack is stopped and every bag of the replay store is read back (``corrupt_bags``:
bags listed in the index that do not read, or are missing). Results: ``bench/results/faults.json``
with, per task and node, ``tries``, ``survived``, ``corrupt_bags``, ``lost_successes`` and
``max_stall_s`` (plus ``max_downtime_s`` and every try). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ppod_ros.io.files import temporary_path  # noqa: E402
from ppod_ros.ros.environment import apply_ros_defaults, cleanup_shm, ros_environment, shm_files  # noqa: E402

NODES = ("sim_node", "replay_node", "learner_node")
TASKS = {
    "corridor": ("config/test_corridor.yaml", ["log.checkpoint_every=2"]),
    # finer rollouts than shipped (2048 steps x 32 envs) so that checkpoints come every few seconds
    "sparse_lunar_lander": ("config/sparse_lunar_lander.yaml", ["ppo.num_steps=64", "log.checkpoint_every=2"]),
}
BACK_TIMEOUT = 60.0  # s for a killed node to be back in service before the try counts as lost


def load_avg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


class Stack:
    """``ppod launch`` as a child, its output parsed for node pids, and /diagnostics watched."""

    def __init__(self, config: str, sets: list[str], domain: int, run_dir: Path, log: Path):
        cmd = [
            sys.executable, "-m", "ppod_ros.tools.cli", "launch", str(REPO / config),
            "--domain-id", str(domain), "--run-dir", str(run_dir), "--no-color", "--respawn", "--overwrite",
            "--frames", str(10**9),
            *(a for s in ["ros.respawn_delay=0.5", "ros.diagnostics_period=0.2", "log.tensorboard=false", *sets]
              for a in ("--set", s)),
        ]  # fmt: skip
        env = ros_environment(domain_id=domain)
        env["PYTHONUNBUFFERED"] = "1"
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
        )
        self.lock = threading.Lock()
        self.pids: dict[str, int] = {}
        self.started_at: dict[str, float] = {}
        self.status: dict[str, tuple[float, dict]] = {}  # node -> (received at, values)
        self.first_status: dict[str, tuple[float, dict]] = {}  # node -> first status after its last start
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.log.write(line)
            m = re.search(r"started (\w+) \(pid (\d+)\)", line)
            if m:
                with self.lock:
                    self.pids[m.group(1)] = int(m.group(2))
                    self.started_at[m.group(1)] = time.monotonic()
                    self.first_status.pop(m.group(1), None)
                    self.status.pop(m.group(1), None)
        self.log.flush()

    def on_diagnostics(self, msg) -> None:
        now = time.monotonic()
        for st in msg.status:
            name = st.name.rsplit("/", 1)[-1]
            if name in NODES:
                values = {kv.key: kv.value for kv in st.values}
                with self.lock:
                    self.status[name] = (now, values)
                    self.first_status.setdefault(name, (now, values))

    def value(self, node: str, key: str, default=None):
        with self.lock:
            st = self.status.get(node)
        return default if st is None else st[1].get(key, default)

    def stop(self) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(90)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        return self.proc.returncode


def spin_until(executor, cond, timeout: float, stack: Stack) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
        if cond():
            return True
        if stack.proc.poll() is not None:
            return False
    return False


def in_service(stack: Stack, node: str, num_envs: int) -> bool:
    if node == "sim_node":
        return int(stack.value(node, "steps", 0) or 0) > 0
    if node == "learner_node":
        return int(float(stack.value(node, "steps_in", 0) or 0)) > 0
    states = [stack.value(node, f"slot{k}/state") for k in range(num_envs)]
    return all(s in ("live", "replay") for s in states)


def saving(run_dir: Path, node: str) -> bool:
    """A temporary file of a save is there right now (the store's bags / index, or the checkpoint)."""
    if node == "learner_node":
        return temporary_path(run_dir / "checkpoint.pt").exists()
    d = run_dir / "replay"
    try:
        return any(".tmp" in p.name for p in d.iterdir()) or any(".tmp" in p.name for p in (d / "episodes").iterdir())
    except OSError:
        return False


def corrupt_bags(store_dir: Path) -> tuple[int, int, str]:
    """(bags in the index, bags that do not read back, error of the store load or '')."""
    from ppod_ros.io.bags import read_episode

    index = json.loads((store_dir / "index.json").read_text())
    names = [e["bag"] for kind in ("dr", "dv") for e in index.get(kind) or []]
    bad = 0
    for n in names:
        try:
            read_episode(store_dir / n)
        except Exception:  # noqa: BLE001 - counting what does not read
            bad += 1
    try:
        from ppod_ros.algo.replay import ReplayStore

        ReplayStore.load(store_dir, strict=True)
        err = ""
    except Exception as exc:  # noqa: BLE001
        err = repr(exc)
    return len(names), bad, err


def kill_once(stack: Stack, ex, victim: str, i: int, run_dir: Path, num_envs: int, at_save: bool) -> dict:
    """One SIGKILL of ``victim`` (at a save: the moment a temporary file of one is there, or after
    30 s), then the wait for its respawn and its return to service."""
    hit = False
    if at_save:
        end = time.monotonic() + 30
        while time.monotonic() < end and not saving(run_dir, victim):
            time.sleep(0.0005)
        hit = saving(run_dir, victim)
    with stack.lock:
        pid = stack.pids[victim]
    reported = int(float(stack.value("replay_node", "dr_added", 0) or 0))
    t_kill = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    res: dict = {"node": victim, "try": i, "at_save": at_save, "save_in_progress": hit}
    up = spin_until(ex, lambda: stack.pids.get(victim) != pid and victim in stack.first_status, 30, stack)
    back = up and spin_until(ex, lambda: in_service(stack, victim, num_envs), BACK_TIMEOUT, stack)
    t_back = time.monotonic()
    res["survived"] = bool(back)
    if up:
        t_up = stack.first_status[victim][0]
        res["startup_s"] = round(t_up - stack.started_at[victim], 2)
        if back:
            res["stall_s"] = round(t_back - t_up, 2)
            res["downtime_s"] = round(t_back - t_kill, 2)
    res["lost_successes"] = 0
    if victim == "replay_node" and up:
        restored = int(float(stack.first_status[victim][1].get("dr_added", 0)))
        res["dr_added_before"], res["dr_added_restored"] = reported, restored
        res["lost_successes"] = max(0, reported - restored)
    return res


def run_task(task: str, tries: int, domain: int, rng: random.Random, workdir: Path) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from ppod_ros.core.config import load_config
    from ppod_ros.ros.topics import qos

    config, sets = TASKS[task]
    num_envs = load_config(REPO / config).num_envs
    run_dir = workdir / task
    stack = Stack(config, sets, domain, run_dir, workdir / f"{task}.log")
    node = rclpy.create_node("faults_monitor")
    node.create_subscription(DiagnosticArray, "/diagnostics", stack.on_diagnostics, qos("diagnostics"))
    ex = rclpy.executors.SingleThreadedExecutor()
    ex.add_node(node)
    results: list[dict] = []
    try:
        # training, with a few successes in D_R, before the first kill
        if not spin_until(
            ex,
            lambda: (
                int(float(stack.value("replay_node", "dr_added", 0) or 0)) >= 3
                and in_service(stack, "replay_node", num_envs)
            ),
            600,
            stack,
        ):
            raise SystemExit(f"{task}: the stack did not train (see {workdir / f'{task}.log'})")
        for i in range(tries):
            for victim in NODES:
                spin_until(ex, lambda: False, rng.uniform(1.0, 4.0), stack)  # train a random while
                res = kill_once(stack, ex, victim, i, run_dir, num_envs, at_save=victim != "sim_node" and i % 2 == 1)
                print(f"[{task}] {json.dumps(res)}", flush=True)
                results.append(res)
                if not res["survived"]:
                    break
            if results and not results[-1]["survived"]:
                break
    finally:
        code = stack.stop()
        node.destroy_node()
    store = run_dir / "replay"
    n_bags, bad, err = corrupt_bags(store) if (store / "index.json").exists() else (0, 0, "no store")
    out: dict = {"config": config, "sets": sets, "launcher_exit": code, "bags": n_bags, "store_load_error": err}
    for victim in NODES:
        rs = [r for r in results if r["node"] == victim]
        stalls = [r["stall_s"] for r in rs if "stall_s" in r]
        downs = [r["downtime_s"] for r in rs if "downtime_s" in r]
        out[victim] = {
            "tries": len(rs),
            "survived": sum(r["survived"] for r in rs),
            "corrupt_bags": bad,
            "lost_successes": sum(r["lost_successes"] for r in rs),
            "max_stall_s": max(stalls) if stalls else None,
            "max_downtime_s": max(downs) if downs else None,
            "kills_during_a_save": sum(r["save_in_progress"] for r in rs),
            "runs": rs,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--tries", type=int, default=5, help="kills per node and task")
    ap.add_argument("--domain-id", type=int, default=143)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "faults.json")
    ap.add_argument("--workdir", type=Path, help="keep the runs and launcher logs here (default: a temporary folder)")
    args = ap.parse_args()

    apply_ros_defaults(domain_id=args.domain_id)
    import rclpy

    rclpy.init()
    before = shm_files()
    rng = random.Random(args.seed)
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "load_avg_start": load_avg(), "tasks": {}}
    try:
        with tempfile.TemporaryDirectory(prefix="ppod_faults_") as tmp:
            work = args.workdir or Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            for task in args.tasks:
                print(f"[{task}] load {load_avg()}", flush=True)
                result["tasks"][task] = run_task(task, args.tries, args.domain_id, rng, work)
    finally:
        rclpy.try_shutdown()
        cleanup_shm(before)
    result["load_avg_end"] = load_avg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"{'task':22} {'node':13} tries survived corrupt lost max_stall_s max_downtime_s")
    for task, r in result["tasks"].items():
        for victim in NODES:
            v = r[victim]
            print(
                f"{task:22} {victim:13} {v['tries']:5} {v['survived']:8} {v['corrupt_bags']:7} "
                f"{v['lost_successes']:4} {v['max_stall_s']!s:11} {v['max_downtime_s']!s}"
            )
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
