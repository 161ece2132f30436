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
``OUT/success.png`` (mean, min and max over seeds, the paper's figure style) over every run saved in
``OUT``, this invocation's and earlier ones (``--seeds 2`` alone keeps seeds 0 and 1 in the
summary), and prints frames-to-0.85-success per method.

The paper tuned rho for PPO+D and for PPO+BC separately. ``--rho 0.1 0.3 0.5`` sweeps it: every
run of a method with a replay ratio (``ppod``, ``ppo_bc``, ``ppo_bc_nobuf``) is made once per
value (``OUT/<method>_rho<r>_s<seed>.json``), and ``summary.json`` gets, per method, ``sweep`` (the
mean final success at each rho) and ``best_rho`` (the rho with the highest mean; ties go to the
smaller; ``warning`` when the rhos' seed sets differ). ``--best-rho-from SWEEP/summary.json`` then
runs each method at its own best rho (``OUT/<method>_rho<r>_s<seed>.json``; ``best_rho`` in the
new summary)::

    .venv/bin/python bench/sparse_benchmark.py --methods ppod ppo_bc --seeds 0 --rho 0.1 0.3 0.5 \
        --frames 3000000 --out bench/results/sparse_lunar_lander_rho
    .venv/bin/python bench/sparse_benchmark.py --methods ppod ppo_bc --seeds 0 1 2 3 4 --frames 3000000 \
        --best-rho-from bench/results/sparse_lunar_lander_rho/summary.json --out bench/results/sparse_lunar_lander_best

The training curve samples the policy's actions. ``--evaluate N`` also runs each finished run's
final policy on ``N`` unseen seeds (10000, 10001, ...) at its mode, as ``ppod eval`` does
(``OUT/eval/<run>.json``, kept and skipped when present; a run copied from a sweep is found in the
sweep's ``runs/``), and the summary gets ``eval_success`` and ``eval_endings`` (success, failed,
time_limit) per method.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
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


SWEPT = ("ppod", "ppo_bc", "ppo_bc_nobuf")  # the methods with a replay ratio


def run_key(method: str, seed: int, rho: float | None) -> str:
    """The file stem of one run: ``ppod_s0``, or ``ppod_rho0.3_s0`` in a sweep."""
    return f"{method}_s{seed}" if rho is None else f"{method}_rho{rho:g}_s{seed}"


# a run's file stem, read back: the longest method name first (ppo_bc_nobuf before ppo_bc before ppo)
_RUN_STEM = re.compile(
    r"^(?P<method>"
    + "|".join(sorted(METHODS, key=len, reverse=True))
    + r")(?:_rho(?P<rho>[0-9.e+-]+))?_s(?P<seed>\d+)$"
)


def saved_runs(out: Path) -> tuple[list[str], list[int]]:
    """The methods (in ``METHODS`` order) and seeds of every run saved in ``out``, so that a summary
    covers them all and not only the ones an invocation names (``--seeds 1`` alone keeps seed 0's)."""
    found = [m for p in out.glob("*_s*.json") if (m := _RUN_STEM.match(p.stem))]
    methods = {m["method"] for m in found}
    return [m for m in METHODS if m in methods], sorted({int(m["seed"]) for m in found})


def run_one(
    config: str, method: str, seed: int, frames: int, out: str, extra: list[str], rho: float | None = None
) -> dict:
    from ppod_ros.core.config import effective_replay, load_config
    from ppod_ros.trainer import train

    key = run_key(method, seed, rho)
    overrides = METHODS[method] + [
        f"seed={seed}",
        f"total_frames={frames}",
        f"run_dir={out}/runs/{key}",
        "log.progress=false",
        "log.checkpoint_every=0",
        *extra,
        *([f"replay.rho={rho}"] if rho is not None else []),
    ]
    cfg = load_config(config, overrides)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    s = train(cfg, log=lambda *_: None)
    res = {
        "method": method,
        "seed": seed,
        "rho": effective_replay(cfg).rho,  # the initial rho (0 for the methods that never replay)
        "wall_s": time.perf_counter() - t0,
        "load_avg": {"start": [round(x, 2) for x in load0], "end": [round(x, 2) for x in os.getloadavg()]},
        "config": config,
        "overrides": overrides,
    }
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
    Path(out, f"{key}.json").write_text(json.dumps(res, indent=1))
    return res


def _on_grid(grid, curve, constant: bool):
    """A per-update curve [[frames, value], ...] on the common frame grid (NaN -> 0, 0 at frame 0)."""
    c = np.array([[f, 0.0 if v != v else v] for f, v in curve], dtype=float).reshape(-1, 2)
    if not len(c):  # a run too short for one recorded update
        return np.zeros_like(grid)
    if constant:
        return np.full_like(grid, c[0, 1])
    return np.interp(grid, np.r_[0.0, c[:, 0]], np.r_[0.0, c[:, 1]])


def late_mean(curve, frames: int, share: float = 0.1) -> float | None:
    """The success rate averaged over the updates in the last ``share`` of the budget: less noisy
    than the final value, which is one window of 100 episodes (standard error about 0.05 at 0.7)."""
    late = [v for f, v in curve if f > (1 - share) * frames and v == v]
    return round(float(np.mean(late)), 4) if late else None


def frames_to(curve, level):
    for f, s in curve:
        if s == s and s >= level:
            return f
    return None


def evaluate_runs(out: Path, keys: list[str], episodes: int, also_in: list[Path]) -> None:
    """``OUT/eval/<key>.json``: the final policy of each run at its mode on ``episodes`` unseen seeds."""
    from ppod_ros.tools.evaluate import evaluate

    (out / "eval").mkdir(exist_ok=True)
    for key in keys:
        dest = out / "eval" / f"{key}.json"
        if dest.exists():
            continue
        run_dir = next((d / key for d in [out / "runs", *also_in] if (d / key / "config.yaml").is_file()), None)
        if run_dir is None:
            print(f"{key}: no run folder to evaluate (looked in {out / 'runs'} and {also_in})", flush=True)
            continue
        res = evaluate(run_dir, episodes, 10_000)
        dest.write_text(json.dumps(res, indent=1))
        print(f"{key}: {res['success_rate']:.3f} at the mode on {episodes} unseen seeds, {res['endings']}", flush=True)


def best_rho(sweep: dict[str, float]) -> float:
    """The rho with the highest mean final success (``sweep``: rho as text -> mean); ties: the smaller."""
    return float(min(sweep, key=lambda r: (-sweep[r], float(r))))


def summarise(
    out: Path, methods, seeds, frames: int, level: float, rhos=None, chosen: dict[str, float] | None = None
) -> dict:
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
    chosen = chosen or {}
    # one curve per method (at its best rho with --best-rho-from), or per method and rho in a sweep
    groups = [
        (m, rho, bool(rhos and m in SWEPT))
        for m in methods
        for rho in (rhos if rhos and m in SWEPT else [chosen.get(m)])
    ]
    for m, rho, swept in groups:
        runs = [json.loads(p.read_text()) for s in seeds if (p := out / f"{run_key(m, s, rho)}.json").exists()]
        if not runs:
            continue
        name = m if not swept else f"{m} rho {rho:g}"
        curves = np.array([_on_grid(grid, r["curve"], m == "bc") for r in runs])
        (line,) = ax.plot(grid, curves.mean(0), label=f"{name} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        ax.fill_between(grid, curves.min(0), curves.max(0), alpha=0.2, color=line.get_color())
        if m == "bc" and all(r.get("final_return") is not None for r in runs):
            rets = np.array([np.full_like(grid, r["final_return"]) for r in runs])
        elif all(r.get("return_curve") for r in runs):
            rets = np.array([_on_grid(grid, r["return_curve"], False) for r in runs])
        else:  # runs saved before return curves were recorded
            rets = None
        if rets is not None:
            ax_r.plot(grid, rets.mean(0), color=line.get_color(), label=name)
            ax_r.fill_between(grid, rets.min(0), rets.max(0), alpha=0.2, color=line.get_color())
        hits = [
            frames_to(r["curve"], level) if m != "bc" else (0 if r["final_success"] >= level else None) for r in runs
        ]
        entry = {
            "seeds": [r["seed"] for r in runs],
            "final_success": [r["final_success"] for r in runs],
            "success_last_tenth": [r["final_success"] if m == "bc" else late_mean(r["curve"], frames) for r in runs],
            f"frames_to_{level}": hits,
            "final_return": [r.get("final_return") for r in runs],
            "fps": [r.get("fps") for r in runs],
            "wall_s": [r["wall_s"] for r in runs],
            "rho": sorted({r["rho"] for r in runs if r.get("rho") is not None}) or None,
        }
        evals = [out / "eval" / f"{run_key(m, r['seed'], rho)}.json" for r in runs]
        if m != "bc" and any(e.exists() for e in evals):
            ev = [json.loads(e.read_text()) if e.exists() else None for e in evals]
            entry["eval_success"] = [None if e is None else e["success_rate"] for e in ev]
            entry["eval_endings"] = [None if e is None else e.get("endings") for e in ev]
            entry["eval_episodes"] = sorted({e["episodes"] for e in ev if e is not None})
        if not swept:
            summary["methods"][m] = {**entry, **({"best_rho": chosen[m]} if m in chosen else {})}
        else:  # a sweep: each rho's runs, the mean, and the best rho so far
            sw = summary["methods"].setdefault(m, {"by_rho": {}, "sweep": {}})
            sw["by_rho"][f"{rho:g}"] = entry
            sw["sweep"][f"{rho:g}"] = round(float(np.mean(entry["final_success"])), 4)
            sw["best_rho"] = best_rho(sw["sweep"])
    for m in [m for m in methods if rhos and m in SWEPT and m in summary["methods"]]:
        sw, problems = summary["methods"][m], []
        missing = [f"{r:g}" for r in rhos if f"{r:g}" not in sw["by_rho"]]
        if missing:
            problems.append(f"no run at rho {', '.join(missing)}")
        seed_sets = {tuple(e["seeds"]) for e in sw["by_rho"].values()}
        if len(seed_sets) > 1:  # a failed or missing run: the means are over different seeds
            problems.append(f"the rhos were run on different seeds: {sorted(seed_sets)}")
        if problems:
            sw["warning"] = "; ".join(problems)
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


def main(argv: list[str] | None = None) -> None:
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
    ap.add_argument("--rho", type=float, nargs="+", help="sweep replay.rho: each run of ppod / ppo_bc* once per value")
    ap.add_argument(
        "--best-rho-from", type=Path, metavar="SUMMARY", help="a sweep's summary.json: each method at its best rho"
    )
    ap.add_argument(
        "--evaluate", type=int, default=0, metavar="N", help="also run each final policy on N unseen seeds, at its mode"
    )
    args = ap.parse_args(argv)
    if args.rho and args.best_rho_from:
        ap.error("--rho and --best-rho-from: one or the other")
    rhos = sorted({float(f"{r:g}") for r in args.rho}) if args.rho else None  # 0.3 and 0.30 are one run
    chosen: dict[str, float] = {}
    if args.best_rho_from:
        try:
            sweep = json.loads(args.best_rho_from.read_text())
            chosen = {m: float(sweep["methods"][m]["best_rho"]) for m in args.methods if m in SWEPT}
            # the sweep's other methods too: their saved runs here are keyed by their best rho
            chosen |= {m: float(e["best_rho"]) for m, e in sweep["methods"].items() if m in SWEPT and "best_rho" in e}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            ap.error(
                f"--best-rho-from {args.best_rho_from}: no best_rho for "
                f"{sorted(set(args.methods) & set(SWEPT))} ({exc!r})"
            )
        for m in [m for m in chosen if m in args.methods]:
            if "warning" in sweep["methods"][m]:
                print(f"warning: {args.best_rho_from}, {m}: {sweep['methods'][m]['warning']}", flush=True)
        if sweep.get("frames") != args.frames:
            print(f"warning: the sweep ran {sweep.get('frames')} frames per run, these run {args.frames}", flush=True)
    out = args.out or ROOT / "bench" / "results" / Path(args.config).stem
    out.mkdir(parents=True, exist_ok=True)
    # seed-major order: an interrupted benchmark has every method at its first seeds
    runs = [
        (m, s, rho)
        for s in args.seeds
        for m in args.methods
        for rho in (rhos if rhos and m in SWEPT else [chosen.get(m)])
    ]  # a method at its best rho is keyed by it too: never mistaken for a run at the config's rho
    todo = [] if args.summarise_only else [r for r in runs if not (out / f"{run_key(*r)}.json").exists()]
    print(f"{len(todo)} runs to do, results in {out}", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = {
            pool.submit(
                run_one,
                args.config,
                m,
                s,
                args.frames,
                str(out),
                args.extra,
                rho,
            ): (m, s, rho)
            for m, s, rho in todo
        }
        for f in as_completed(futs):
            key = run_key(*futs[f])
            try:
                r = f.result()
                print(f"{key}: final success {r['final_success']:.2f}, {r['wall_s']:.0f} s", flush=True)
            except Exception as exc:  # noqa: BLE001 - report and go on with the other runs
                print(f"{key} failed: {exc!r}", flush=True)
    if args.evaluate > 0:
        done = [run_key(*r) for r in runs if r[0] != "bc" and (out / f"{run_key(*r)}.json").exists()]
        evaluate_runs(out, done, args.evaluate, [args.best_rho_from.parent / "runs"] if args.best_rho_from else [])
    # every run in the folder, not only this invocation's: a later --seeds 1 keeps seed 0 in the summary
    saved_methods, saved_seeds = saved_runs(out)
    methods = [m for m in METHODS if m in args.methods or m in saved_methods]
    seeds = sorted(set(args.seeds) | set(saved_seeds))
    summary = summarise(out, methods, seeds, args.frames, args.level, rhos, chosen)
    if args.best_rho_from:
        summary["best_rho_from"] = str(args.best_rho_from)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(
        "\n| method | rho | seeds | final success (per seed) | mean over the last tenth (per seed) "
        f"| final return (per seed) | frames to {args.level} (per seed) |"
        "\n|---|---|---|---|---|---|---|"
    )
    for m, entry in summary["methods"].items():
        rows = entry["by_rho"].items() if "by_rho" in entry else [(None, entry)]
        for rho, r in rows:
            rho = rho or ", ".join(f"{x:g}" for x in r["rho"] or []) or "-"
            fs = ", ".join(f"{x:.2f}" for x in r["final_success"])
            late = ", ".join("-" if x is None else f"{x:.2f}" for x in r["success_last_tenth"])
            fr = ", ".join("-" if x is None else f"{x:.2f}" for x in r["final_return"])
            ft = ", ".join("not reached" if x is None else f"{x / 1e6:.2f} M" for x in r[f"frames_to_{args.level}"])
            print(f"| {m} | {rho} | {len(r['seeds'])} | {fs} | {late} | {fr} | {ft} |")
        if entry.get("eval_success"):
            ev = [x for x in entry["eval_success"] if x is not None]
            per = ", ".join("-" if x is None else f"{x:.3f}" for x in entry["eval_success"])
            print(f"{m}: at the mode on {entry['eval_episodes']} unseen seeds: {per} (mean {np.mean(ev):.3f})")
        if "best_rho" in entry and "sweep" in entry:
            print(f"best rho for {m}: {entry['best_rho']:g} (mean final success per rho: {entry['sweep']})")
        if "warning" in entry:
            print(f"warning: {m}: {entry['warning']}")


if __name__ == "__main__":
    main()
