"""PPO+D against its baselines on a sparse task, several seeds, one frame budget, one command.

    .venv/bin/python bench/sparse_benchmark.py --config config/sparse_lunar_lander.yaml \
        --methods ppod ppo ppo_bc ppo_bc_nobuf bc --seeds 0 1 2 --frames 2000000 --jobs 2

Methods: ``ppod`` (PPO+D), ``ppo`` (vanilla, rho = phi = 0), ``ppo_bc`` (replayed episodes update
with a behaviour-cloning loss, the agent's successes enter D_R), ``ppo_bc_nobuf`` (the same with
D_R holding the demonstrations only), ``bc`` (supervised on the demonstrations, then evaluated).

Frames are the transitions the learner trains on, replayed ones included (all methods get the same
budget of learner steps); the live frames are recorded too. Success is the rate over the last 100
live episodes. Each run writes ``OUT/<method>_s<seed>.json`` as soon as it ends and existing runs are
skipped, so an interrupted benchmark resumes. At the end it writes ``OUT/summary.json`` and
``OUT/success.png`` (mean, min and max over seeds, the paper's figure style) and prints
frames-to-0.85-success per method.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

METHODS = {
    "ppod": ["algo=ppod"],
    "ppo": ["algo=ppo"],
    "ppo_bc": ["algo=ppo_bc", "replay.add_successes=true"],
    "ppo_bc_nobuf": ["algo=ppo_bc", "replay.add_successes=false"],
    "bc": ["algo=bc"],
}


def run_one(config: str, method: str, seed: int, frames: int, out: str, extra: list[str]) -> dict:
    from ppod_ros.core.config import load_config
    from ppod_ros.trainer import train

    overrides = METHODS[method] + [
        f"seed={seed}",
        f"total_frames={frames}",
        f"run_dir={out}/runs/{method}_s{seed}",
        "log.progress=false",
        "log.checkpoint_every=0",
        *extra,
    ]
    cfg = load_config(config, overrides)
    t0 = time.perf_counter()
    s = train(cfg, log=lambda *_: None)
    res = {"method": method, "seed": seed, "wall_s": time.perf_counter() - t0, "config": config, "overrides": overrides}
    if method == "bc":
        res.update(
            final_success=s["success_rate"],
            final_return=s.get("mean_return"),
            curve=[[0, s["success_rate"]], [frames, s["success_rate"]]],
            live_curve=None,
        )
    else:
        res.update(
            final_success=s["success_rate"],
            final_return=s.get("mean_return"),
            frames=s["frames"],
            live_frames=s["live_frames"],
            curve=[[h["frames"], h["success_rate"]] for h in s["history"]],
            live_curve=[[h["live_frames"], h["success_rate"]] for h in s["history"]],
            return_curve=[[h["frames"], h["mean_return"]] for h in s["history"]],
            fps=s["frames"] / max(res["wall_s"], 1e-9),
            final_rho=s.get("rho"),
            final_dr=s.get("dr_size"),
        )
    Path(out, f"{method}_s{seed}.json").write_text(json.dumps(res, indent=1))
    return res


def _on_grid(grid, curve, constant: bool):
    """A per-update curve [[frames, value], ...] on the common frame grid (NaN -> 0, 0 at frame 0)."""
    c = np.array([[f, 0.0 if v != v else v] for f, v in curve], dtype=float)
    if constant:
        return np.full_like(grid, c[0, 1])
    return np.interp(grid, np.r_[0.0, c[:, 0]], np.r_[0.0, c[:, 1]])


def frames_to(curve, level):
    for f, s in curve:
        if s == s and s >= level:
            return f
    return None


def summarise(out: Path, methods, seeds, frames: int, level: float) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.linspace(0, frames, 101)
    summary = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "frames": frames,
        "level": level,
        "methods": {},
    }
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(12, 4.2))
    for m in methods:
        runs = [json.loads(p.read_text()) for s in seeds if (p := out / f"{m}_s{s}.json").exists()]
        if not runs:
            continue
        curves = np.array([_on_grid(grid, r["curve"], m == "bc") for r in runs])
        (line,) = ax.plot(grid, curves.mean(0), label=f"{m} ({len(runs)} seeds)")
        ax.fill_between(grid, curves.min(0), curves.max(0), alpha=0.2, color=line.get_color())
        if m == "bc" and all(r.get("final_return") is not None for r in runs):
            rets = np.array([np.full_like(grid, r["final_return"]) for r in runs])
        elif all(r.get("return_curve") for r in runs):
            rets = np.array([_on_grid(grid, r["return_curve"], False) for r in runs])
        else:  # runs saved before return curves were recorded
            rets = None
        if rets is not None:
            ax_r.plot(grid, rets.mean(0), color=line.get_color(), label=f"{m} ({len(runs)} seeds)")
            ax_r.fill_between(grid, rets.min(0), rets.max(0), alpha=0.2, color=line.get_color())
        hits = [
            frames_to(r["curve"], level) if m != "bc" else (0 if r["final_success"] >= level else None) for r in runs
        ]
        summary["methods"][m] = {
            "seeds": [r["seed"] for r in runs],
            "final_success": [r["final_success"] for r in runs],
            f"frames_to_{level}": hits,
            "final_return": [r.get("final_return") for r in runs],
            "fps": [r.get("fps") for r in runs],
            "wall_s": [r["wall_s"] for r in runs],
        }
    ax.set_xlabel("frames (learner steps, replayed included)")
    ax.set_ylabel("success rate (last 100 live episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax_r.set_xlabel("frames (learner steps, replayed included)")
    ax_r.set_ylabel("return (last 100 live episodes)")
    ax_r.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=120)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="config/sparse_lunar_lander.yaml")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=2_000_000)
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel (one core each)")
    ap.add_argument("--level", type=float, default=0.85)
    ap.add_argument("--out", type=Path, help="default bench/results/<config name>")
    ap.add_argument("--set", dest="extra", action="append", default=[], help="extra config override for every run")
    ap.add_argument("--summarise-only", action="store_true", help="no new runs: table, JSON and plot of the saved ones")
    args = ap.parse_args()
    out = args.out or ROOT / "bench" / "results" / Path(args.config).stem
    out.mkdir(parents=True, exist_ok=True)
    # seed-major order: an interrupted benchmark has every method at its first seeds
    todo = (
        []
        if args.summarise_only
        else [(m, s) for s in args.seeds for m in args.methods if not (out / f"{m}_s{s}.json").exists()]
    )
    print(f"{len(todo)} runs to do, results in {out}", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = {pool.submit(run_one, args.config, m, s, args.frames, str(out), args.extra): (m, s) for m, s in todo}
        for f in as_completed(futs):
            m, s = futs[f]
            try:
                r = f.result()
                print(f"{m} seed {s}: final success {r['final_success']:.2f}, {r['wall_s']:.0f} s", flush=True)
            except Exception as exc:  # noqa: BLE001 - report and go on with the other runs
                print(f"{m} seed {s} failed: {exc!r}", flush=True)
    summary = summarise(out, args.methods, args.seeds, args.frames, args.level)
    print(
        f"\n| method | seeds | final success (per seed) | final return (per seed) | frames to {args.level} (per seed) |"
        "\n|---|---|---|---|---|"
    )
    for m, r in summary["methods"].items():
        fs = ", ".join(f"{x:.2f}" for x in r["final_success"])
        fr = ", ".join("-" if x is None else f"{x:.2f}" for x in r["final_return"])
        ft = ", ".join("not reached" if x is None else f"{x / 1e6:.2f} M" for x in r[f"frames_to_{args.level}"])
        print(f"| {m} | {len(r['seeds'])} | {fs} | {fr} | {ft} |")


if __name__ == "__main__":
    main()
