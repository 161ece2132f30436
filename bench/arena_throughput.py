"""Arena training throughput on this machine: the env alone, training in process, training over ROS.

    .venv/bin/python bench/arena_throughput.py                          # both tasks, everything (~35 min)
    .venv/bin/python bench/arena_throughput.py --tasks one_box_easy_mini --parts env inprocess
    .venv/bin/python bench/arena_throughput.py --set ppo.epochs=2       # any override, for every run

For each task (``config/<task>.yaml`` as shipped, updates included), one invocation measures on the
same cores, one after the other:

* ``env``: the limit. The task's ``num_envs`` envs stepped one after the other in one process with
  uniformly random actions, resetting when an episode ends; env steps per wall-clock second.
* ``inprocess``: ``ppod train CONFIG`` for ``--updates`` + 1 updates. The first update (start-up,
  the first rollout) is left out: frames/s is the frames of updates 2.. over their time, rollout
  *and* PPO update included, from the run's own history.
* ``ros``: ``ppod launch CONFIG`` (sim_node, replay_node, learner_node on DDS over loopback), the
  same budget and the same measure.
* ``contended``: ``inprocess`` again beside one busy-loop process (one core's worth of other work);
  ``contended_ratio`` = its frames/s over the quiet one.
* ``profile``: ``inprocess`` under cProfile, with the envs in the profiled process
  (``env_processes=0``; slower; only its shares count): env (``env.step`` and
  ``reset``), inference (``model.act``), update (``PPO.update``), storage and the rest. Messaging,
  the cost ROS adds, is the CPU time per frame of the ``ros`` run above the ``inprocess`` one
  (all processes, ``getrusage(RUSAGE_CHILDREN)``).

Every run records the load average at its start. Run this alone on the machine: anything beside it
changes every number. Results: printed, and saved to ``bench/results/arena_throughput.json`` (per
task ``env_steps_per_s``, ``train_fps_inprocess``, ``train_fps_ros``, ``contended_ratio``,
``load_avg`` and the details); ``--out`` picks another file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ppod_ros.ros.environment import apply_ros_defaults  # noqa: E402

PARTS = ("env", "inprocess", "ros", "contended", "profile")
DOMAIN_ID = 147


def load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


# -- (a) the env alone ---------------------------------------------------------------------------
def env_only(config: str, overrides: list[str], seconds: float) -> dict:
    from ppod_ros.core.config import load_config
    from ppod_ros.experiment import build

    cfg = load_config(config, overrides)
    exp = build(cfg, log=lambda s: None)
    envs = [exp.env() for _ in range(cfg.num_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
        env.action_space.seed(i)
    steps = resets = 0
    cpu0, t0 = time.process_time(), time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for env in envs:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            steps += 1
            if term or trunc:
                env.reset()
                resets += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    for env in envs:
        env.close()
    return {
        "envs": cfg.num_envs,
        "steps": steps,
        "resets": resets,
        "wall_s": wall,
        "steps_per_s": steps / wall,
        "steps_per_cpu_s": steps / max(cpu, 1e-9),
    }


# -- (b, c) training runs ------------------------------------------------------------------------
def steady_fps(history: list[dict]) -> tuple[float, int, float]:
    """Frames/s over updates 2.. of a run's history: ``(fps, frames, seconds)``."""
    rows = [r for r in history if r.get("fps", 0) > 0]
    if len(rows) < 2:
        raise RuntimeError(f"need at least 2 updates in the history, got {len(rows)}")
    frames = secs = 0.0
    for prev, row in zip(rows[:-1], rows[1:]):
        df = row["frames"] - prev["frames"]
        frames += df
        secs += df / row["fps"]
    return frames / secs, int(frames), secs


def training(
    kind: str,
    config: str,
    overrides: list[str],
    frames: int,
    tmp: Path,
    env: dict,
    timeout: float,
    wrap=None,
    tree: Path = ROOT,
):
    run_dir = tmp / kind
    cli = [sys.executable, "-m", "ppod_ros.tools.cli"]
    if wrap is not None:
        cli = [sys.executable, *wrap, "-m", "ppod_ros.tools.cli"]
    sets = ["--set", "log.tensorboard=false", "--set", "log.checkpoint_every=0", "--frames", str(frames)]
    sets += [a for s in overrides for a in ("--set", s)]
    if kind.startswith("ros"):
        cmd = [*cli, "launch", config, "--run-dir", str(run_dir), "--domain-id", str(DOMAIN_ID), "--no-color", *sets]
    else:
        cmd = [*cli, "train", config, "--run-dir", str(run_dir), "--no-progress", *sets]
    la = load()
    print(f"  [{kind}] load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}: {' '.join(cmd[3:])}", flush=True)
    log = tmp / f"{kind}.log"
    cpu0, t0 = children_cpu(), time.perf_counter()
    with open(log, "wb") as fh:
        code = subprocess.run(cmd, cwd=tree, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout).returncode
    wall, cpu = time.perf_counter() - t0, children_cpu() - cpu0
    summary = run_dir / "summary.json"
    if code != 0 or not summary.exists():
        raise SystemExit(f"{kind} run failed (exit {code}); its log:\n{log.read_text(errors='replace')[-3000:]}")
    s = json.loads(summary.read_text())
    fps, f, secs = steady_fps(s["history"])
    row = {
        "fps": fps,
        "measured_frames": f,
        "measured_s": secs,
        "frames": int(s["frames"]),
        "updates": int(s["updates"]),
        "process_wall_s": wall,
        "cpu_s": cpu,
        "cpu_ms_per_frame": 1000.0 * cpu / max(int(s["frames"]), 1),
        "load_avg": la,
    }
    print(
        f"  [{kind}] {fps:.0f} frames/s over updates 2..{row['updates']} ({f} frames in {secs:.0f} s), "
        f"{cpu:.0f} CPU-s for the whole run",
        flush=True,
    )
    return row, run_dir


def _commit(tree: Path) -> str:
    out = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() or "?"


def profile_shares(prof: Path) -> dict:
    st = pstats.Stats(str(prof))
    total = max(v[3] for v in st.stats.values())  # cumulative time of the outermost call
    want = {
        "env": [("arena.py", "step"), ("arena.py", "reset")],
        "inference": [("models.py", "act")],
        "update": [("ppo.py", "update")],
        "storage": [("storage.py", "insert")],
        "render": [("~", "<built-in method pybullet.getCameraImage>")],
    }
    out = {}
    for name, keys in want.items():
        cum = 0.0
        for (file, _line, func), v in st.stats.items():
            if any(file.endswith(f) and func == fn for f, fn in keys):
                cum += v[3]
        out[name] = cum / total
    out["other"] = max(0.0, 1.0 - out["env"] - out["inference"] - out["update"] - out["storage"])
    out["total_s"] = total
    return out


def busy_loop() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


# -- main ----------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["one_box_easy", "one_box_easy_mini"], help="config/<task>.yaml")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    ap.add_argument("--updates", type=int, default=3, help="updates measured per run (one more runs first)")
    ap.add_argument("--env-seconds", type=float, default=30.0)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="GROUP.KEY=VALUE")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per training run")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "arena_throughput.json")
    ap.add_argument("--keep", action="store_true", help="keep the runs' folders and logs (printed)")
    ap.add_argument(
        "--baseline",
        type=Path,
        help="another checkout (e.g. a git worktree of an earlier commit): its in-process and ROS runs "
        "go beside these ones, each right before the run it compares with",
    )
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME:GROUP.KEY=V[,...]",
        help="an extra in-process run with these overrides (repeatable)",
    )
    args = ap.parse_args(argv)

    apply_ros_defaults()  # LOCALHOST discovery unless the caller set it
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(DOMAIN_ID))
    result: dict = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": " ".join([Path(sys.argv[0]).as_posix(), *(argv if argv is not None else sys.argv[1:])]),
        "commit": _commit(ROOT),
        "overrides": args.overrides,
        "updates_measured": args.updates,
        "load_avg_start": load(),
        "tasks": {},
    }
    tmp_root = Path(tempfile.mkdtemp(prefix="arena_throughput_"))
    for task in args.tasks:
        config = f"config/{task}.yaml"
        from ppod_ros.core.config import load_config

        cfg = load_config(ROOT / config, args.overrides)
        rollout = cfg.num_envs * cfg.ppo.num_steps
        frames = rollout * (args.updates + 1)
        print(f"{task}: {cfg.num_envs} envs x {cfg.ppo.num_steps} steps = {rollout} frames per update", flush=True)
        tmp = tmp_root / task
        tmp.mkdir(parents=True)
        r: dict = {
            "config": config,
            "num_envs": cfg.num_envs,
            "num_steps": cfg.ppo.num_steps,
            "load_avg": load(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        if "env" in args.parts:
            r["env"] = env_only(str(ROOT / config), args.overrides, args.env_seconds)
            r["env_steps_per_s"] = r["env"]["steps_per_s"]
            print(
                f"  [env] {r['env_steps_per_s']:.0f} steps/s ({r['env']['steps_per_cpu_s']:.0f} per CPU-s)", flush=True
            )
        base = args.baseline.resolve() if args.baseline else None
        if base is not None:
            r["baseline"] = {"tree": str(base), "commit": _commit(base)}
        for part in ("inprocess", "ros"):
            if part not in args.parts:
                continue
            if base is not None:
                r["baseline"][part], _ = training(
                    f"baseline_{part}", config, args.overrides, frames, tmp, env, args.timeout, tree=base
                )
            r[part], _ = training(part, config, args.overrides, frames, tmp, env, args.timeout)
            r[f"train_fps_{part}"] = r[part]["fps"]
            if base is not None:
                r[f"speedup_{part}"] = r[part]["fps"] / r["baseline"][part]["fps"]
        for v in args.variant:
            name, _, sets = v.partition(":")
            extra = [x for x in sets.split(",") if x]
            row, _ = training(f"variant_{name}", config, [*args.overrides, *extra], frames, tmp, env, args.timeout)
            r.setdefault("variants", {})[name] = {"overrides": extra, **row}
        if "contended" in args.parts:
            trees = ([("baseline_contended", base)] if base is not None else []) + [("contended", ROOT)]
            for kind, tree in trees:
                busy = busy_loop()
                try:
                    time.sleep(2.0)
                    row, _ = training(kind, config, args.overrides, frames, tmp, env, args.timeout, tree=tree)
                finally:
                    busy.kill()
                    busy.wait()
                if tree is ROOT:
                    r["contended"] = row
                else:
                    r["baseline"]["contended"] = row
            r["train_fps_contended"] = r["contended"]["fps"]
        if "profile" in args.parts:
            prof = tmp / "profile.prof"
            row, _ = training(
                "profile",
                config,
                [*args.overrides, "env_processes=0"],  # the envs in the profiled process
                rollout * 3,
                tmp,
                env,
                args.timeout,
                wrap=["-m", "cProfile", "-o", str(prof)],
            )
            r["profile"] = {**profile_shares(prof), "fps_under_cprofile": row["fps"]}
            print(
                "  [profile] "
                + ", ".join(
                    f"{k} {v:.0%}" for k, v in r["profile"].items() if k not in ("total_s", "fps_under_cprofile")
                ),
                flush=True,
            )
        if "inprocess" in r and "env" in r:
            r["train_over_env"] = r["train_fps_inprocess"] / r["env_steps_per_s"]
        if "inprocess" in r and "ros" in r:
            r["ros_over_inprocess"] = r["train_fps_ros"] / r["train_fps_inprocess"]
            r["messaging_cpu_ms_per_frame"] = r["ros"]["cpu_ms_per_frame"] - r["inprocess"]["cpu_ms_per_frame"]
        if "inprocess" in r and "contended" in r:
            r["contended_ratio"] = r["train_fps_contended"] / r["train_fps_inprocess"]
            b = r.get("baseline", {})
            if "inprocess" in b and "contended" in b:
                r["baseline_contended_ratio"] = b["contended"]["fps"] / b["inprocess"]["fps"]
        result["tasks"][task] = r
    result["load_avg_end"] = load()

    print("\n| task | env steps/s | train fps in process | train/env | over ROS | ROS/in process | contended ratio |")
    print("|---|---|---|---|---|---|---|")
    for task, r in result["tasks"].items():

        def f(k, fmt="{:.0f}", r=r):
            return fmt.format(r[k]) if k in r else "-"

        print(
            f"| {task} | {f('env_steps_per_s')} | {f('train_fps_inprocess')} | {f('train_over_env', '{:.2f}')} | "
            f"{f('train_fps_ros')} | {f('ros_over_inprocess', '{:.2f}')} | {f('contended_ratio', '{:.2f}')} |"
        )
    print(f"load average {result['load_avg_start']} at the start, {result['load_avg_end']} at the end")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.exists():  # tasks measured by an earlier invocation stay, with their own time and machine
        try:
            old = json.loads(args.out.read_text())
        except json.JSONDecodeError:
            old = {}
        for task, r in old.get("tasks", {}).items():  # and the parts of a task this run did not measure
            if task not in result["tasks"]:
                result["tasks"][task] = {**r, "from_run": {k: old.get(k) for k in ("time", "command", "commit")}}
            else:
                kept = {k: v for k, v in r.items() if k not in result["tasks"][task]}
                if kept:
                    kept["kept_from_run"] = {k: old.get(k) for k in ("time", "command", "commit")}
                result["tasks"][task] = {**kept, **result["tasks"][task]}
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"saved {args.out}")
    if args.keep:
        print(f"runs and logs kept in {tmp_root}")
    else:
        import shutil

        shutil.rmtree(tmp_root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
