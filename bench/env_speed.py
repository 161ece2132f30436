"""Raw arena env speed: steps/s (physics + first-person render) on one core and with two processes.

    .venv/bin/python bench/env_speed.py                 # full run, ~2 minutes on 2 cores
    .venv/bin/python bench/env_speed.py --seconds 2     # quicker, noisier

Measures, in the same run so that the numbers compare:

* ``bare frame``: one ``pybullet.getCameraImage`` (ER_TINY_RENDERER, DIRECT) of a minimal scene
  (a floor, six boxes, a sphere) at 84 x 84 and 64 x 64 -- the renderer alone;
* ``arena frame``: the same call on an arena's first-person camera (the env's scene, no physics);
* ``env step``: ``env.step`` with uniformly random actions (frame-skip 2 = 4 physics sub-steps,
  the controller, the goal test and one render), for every task at 84 x 84 and 64 x 64 and for the
  reduced variants at their default 64 x 64; ``reset`` when an episode ends (rarely: time limit).

Every row is measured in wall-clock time and in the process's own CPU time ("per CPU-s", which is
what one core delivers and is robust to other load on the machine); "2 procs" sums two processes
stepping their own env at the same time (the machine has 2 cores). The ratios compare the env step
with the frame alone, per CPU-second. Results are printed as a markdown table and saved to
``bench/results/env_speed.json`` (with the load average, for context).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _bare_frames(res: int, seconds: float) -> float:
    import pybullet as p

    cid = p.connect(p.DIRECT)
    try:
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[20, 20, 0.5], physicsClientId=cid)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[20, 20, 0.5], rgbaColor=[0.5, 0.5, 0.5, 1], physicsClientId=cid
        )
        p.createMultiBody(0, col, vis, [20, 20, -0.5], physicsClientId=cid)
        for i in range(6):
            vis = p.createVisualShape(
                p.GEOM_BOX, halfExtents=[2, 2, 1], rgbaColor=[0.7, 0.5, 0.3, 1], physicsClientId=cid
            )
            p.createMultiBody(0, -1, vis, [5 + 5 * i, 20, 1], physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=1.5, rgbaColor=[0, 1, 0, 1], physicsClientId=cid)
        p.createMultiBody(0, -1, vis, [10, 25, 3.5], physicsClientId=cid)
        view = p.computeViewMatrix([20, 2, 0.8], [20, 22, 0.5], [0, 0, 1], physicsClientId=cid)
        proj = p.computeProjectionMatrixFOV(70, 1, 0.02, 80, physicsClientId=cid)

        def one():
            p.getCameraImage(
                res, res, view, proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=cid
            )

        return _rate(one, seconds)
    finally:
        p.disconnect(cid)


def _rate(fn, seconds: float, warmup: int = 20) -> dict:
    """Calls per second of wall-clock time and per second of this process's CPU time."""
    for _ in range(warmup):
        fn()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        for _ in range(20):
            fn()
        n += 20
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return {"wall": n / dt, "cpu": n / max(time.process_time() - c0, 1e-9)}


def _arena_frames(task: str, reduced: bool, res: int, seconds: float) -> float:
    from ppod_ros.envs.arena import make_arena

    env = make_arena(task, reduced=reduced, resolution=res)
    try:
        env.reset(seed=0)
        return _rate(env._render_obs, seconds)
    finally:
        env.close()


def _env_steps(task: str, reduced: bool, res: int | None, seconds: float, seed: int = 0) -> dict:
    """Env steps per second; also how much of each step's CPU time is the render itself (the
    renderer is timed inside the very steps measured, so the rest is physics + Python)."""
    from ppod_ros.envs.arena import make_arena

    env = make_arena(task, reduced=reduced, resolution=res)
    rng = np.random.default_rng(seed)
    render = env._render_obs
    spent = {"render": 0.0, "n": 0}

    def timed_render():
        c0 = time.process_time()
        out = render()
        spent["render"] += time.process_time() - c0
        spent["n"] += 1
        return out

    env._render_obs = timed_render
    try:
        env.reset(seed=seed)
        state = {"done": False}

        def one():
            if state["done"]:
                env.reset()
            _, _, te, tr, _ = env.step(int(rng.integers(9)))
            state["done"] = te or tr

        spent.update(render=0.0, n=0)
        c0 = time.process_time()
        r = _rate(one, seconds)
        total = time.process_time() - c0
        frames = max(spent["n"], 1)
        r["render_cpu_share"] = spent["render"] / max(total, 1e-9)
        r["render_ms"] = 1e3 * spent["render"] / frames
        r["overhead_ms"] = 1e3 * (total - spent["render"]) / frames
        return r
    finally:
        env.close()


def _worker(args):
    kind, kw = args
    fn = {"bare": _bare_frames, "arena": _arena_frames, "env": _env_steps}[kind]
    return fn(**kw)


def measure(kind: str, procs: int, **kw) -> dict:
    """Aggregate rates (sums over processes) of ``procs`` processes running the same measurement
    at once."""
    if procs == 1:
        return _worker((kind, kw))
    ctx = mp.get_context("spawn")
    with ctx.Pool(procs) as pool:
        rates = pool.map(_worker, [(kind, dict(kw, **({"seed": i} if kind == "env" else {}))) for i in range(procs)])
    out = {k: float(sum(r[k] for r in rates)) for k in ("wall", "cpu")}
    for k in ("render_cpu_share", "render_ms", "overhead_ms"):
        if k in rates[0]:
            out[k] = float(np.mean([r[k] for r in rates]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="measuring time per row and process count")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "env_speed.json")
    ap.add_argument("--tasks", default="one_box_easy,one_box_hard,two_boxes_easy,two_boxes_hard")
    args = ap.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    sec = args.seconds

    rows = []

    def row(label, kind, **kw):
        r1 = measure(kind, 1, seconds=sec, **kw)
        r2 = measure(kind, 2, seconds=sec, **kw)
        rows.append(
            {
                "what": label,
                "kind": kind,
                **kw,
                "per_s_1proc": round(r1["wall"], 1),
                "per_cpu_s_1proc": round(r1["cpu"], 1),
                "per_s_2procs": round(r2["wall"], 1),
                "per_cpu_s_2procs": round(r2["cpu"], 1),
                **{k: round(r1[k], 4) for k in ("render_cpu_share", "render_ms", "overhead_ms") if k in r1},
            }
        )
        extra = (
            f"   render {100 * r1['render_cpu_share']:.0f} % of a step, other {r1['overhead_ms']:.2f} ms"
            if "overhead_ms" in r1
            else ""
        )
        print(
            f"{label:<40} 1 proc {r1['wall']:6.0f}/s ({r1['cpu']:6.0f} per CPU-s)   "
            f"2 procs {r2['wall']:6.0f}/s ({r2['cpu']:6.0f} per CPU-s){extra}",
            flush=True,
        )

    load0 = os.getloadavg()
    print(f"python {platform.python_version()}, {os.cpu_count()} cpus, {sec:g} s per measurement")
    for res in (84, 64):
        row(f"bare frame {res}x{res}", "bare", res=res)
    for res in (84, 64):
        row(f"arena frame one_box_easy {res}x{res}", "arena", task="one_box_easy", reduced=False, res=res)
    for t in tasks:
        for res in (84, 64):
            row(f"env step {t} {res}x{res}", "env", task=t, reduced=False, res=res)
    for t in tasks:
        row(f"env step {t}_mini 64x64", "env", task=t, reduced=True, res=None)

    bare = {r["res"]: r for r in rows if r["kind"] == "bare"}
    arena = {r["res"]: r for r in rows if r["kind"] == "arena"}
    for r in rows:
        if r["kind"] == "env":
            res = r.get("res") or 64
            r["vs_bare_frame_cpu"] = round(r["per_cpu_s_1proc"] / bare[res]["per_cpu_s_1proc"], 3)
            r["vs_arena_frame_cpu"] = round(r["per_cpu_s_1proc"] / arena[res]["per_cpu_s_1proc"], 3)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "seconds": sec,
        "load_avg_at_start": load0,
        "load_avg_at_end": os.getloadavg(),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        "note": "per_cpu_s = calls per second of the process's own CPU time (robust to other load "
        "on the machine); per_s = wall clock (2 procs: summed over both)",
    }
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"\nload average at start {load0[0]:.1f}, at end {os.getloadavg()[0]:.1f}\n")
    print(
        "| measurement | 1 process /s | per CPU-s | 2 processes /s (sum) | 2 procs per CPU-s (sum) "
        "| render share of a step | physics + Python per step | vs bare frame | vs arena frame |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rb = f"{r['vs_bare_frame_cpu']:.2f}" if "vs_bare_frame_cpu" in r else ""
        ra = f"{r['vs_arena_frame_cpu']:.2f}" if "vs_arena_frame_cpu" in r else ""
        sh = f"{100 * r['render_cpu_share']:.0f} %" if "render_cpu_share" in r else ""
        oh = f"{r['overhead_ms']:.2f} ms" if "overhead_ms" in r else ""
        print(
            f"| {r['what']} | {r['per_s_1proc']:.0f} | {r['per_cpu_s_1proc']:.0f} | {r['per_s_2procs']:.0f} "
            f"| {r['per_cpu_s_2procs']:.0f} | {sh} | {oh} | {rb} | {ra} |"
        )
    print(f"\nsaved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
