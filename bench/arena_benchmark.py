"""PPO+D against its baselines on the arenas, from each arena's one shipped demonstration.

    .venv/bin/python bench/arena_benchmark.py --task one_box_easy_mini --methods ppod ppo --seeds 0 \
        --frames 1000000                       # -> bench/results/arena/one_box_easy_mini/

Methods: ``ppod`` (PPO+D, the shipped config), ``ppo`` (vanilla, rho = phi = 0), ``ppo_bc`` (the
demonstration and the successes in D_R replayed with a behaviour-cloning loss, at the config's rho,
phi = 0: no value buffer, as in the paper), ``bc`` (supervised on the demonstration, then
evaluated). Every run is ``ppod train config/<task>.yaml`` in its own process, checkpointing every
``--checkpoint-every`` updates into ``OUT/runs/<method>_s<seed>``; running the same command again
(or with a larger ``--frames``) continues each run with ``--resume`` from its last checkpoint, and
its history (one row per update) continues too, so a run can be carried over several sittings.

Every run keeps its policy every ``--snapshot-every`` frames (``log.snapshot_every``). With
``--evaluate`` each run's final policy then plays 50 unseen seeds (``ppod eval``: success rate,
mean and median length against the demonstration's), and the paths of its live episodes are drawn
at several snapshots and at the end (the paper's Figure S1), with a GIF of one final episode:
``OUT/eval_<method>_s<seed>.json``, ``OUT/paths_<method>_s<seed>_<frames>.png``,
``OUT/episode_<method>_s<seed>.gif``, and what D_R and D_V held at those snapshots (``ppod buffers``:
``OUT/buffers_<method>_s<seed>_<frames>.png``); ``summary.json`` gets ``eval_success`` and lengths.

Per update the history records the success rate over the last 100 live episodes, the mean return
and length, rho, phi, |D_R|, |D_V|, the replay share of the update's frames, the entropy, the
critic's max V on the demonstration's states, the policy's mean probability of the replayed
actions and the KL and clip fraction over the live steps (``replay_prob``, ``approx_kl_live``,
``clip_fraction_live``: ``ppod_ros/algo/ppo.py``), and the training's wall time (``time``, carried over
the sittings; ``train_time_s`` is its value at the last update). ``OUT/<method>_s<seed>.json``
holds each run's curve, ``OUT/summary.json`` per method ``final_success`` (a list, one per seed),
``frames``, ``frames_to_0.5``, ``frames_to_0.9``, ``best_success``, and the replay share and the
entropy over the last 20 updates, and ``OUT/success.png`` the mean/min/max success over seeds.
Run it alone on the machine: the load average at the start and end of each run is recorded.
Each run records the arena camera it was trained with (``runs/<method>_s<seed>.camera.json``,
``camera`` in ``<method>_s<seed>.json``); a run trained with another camera is not carried on.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ppod_ros.experiment import REPLAY_KEYS  # noqa: E402  (the run logger's own list)

# PPO+BC is the paper's: the demonstration (and, as D_R, the successes) replayed with the BC loss,
# no value buffer (phi 0: cloning D_V's failures would be a baseline the paper did not run)
METHODS = {"ppod": [], "ppo": ["algo=ppo"], "ppo_bc": ["algo=ppo_bc", "replay.phi=0"], "bc": ["algo=bc"]}
# what the history keeps of each update's row
KEYS = (
    "frames",
    "time",
    *REPLAY_KEYS,
    "demo_value_max",
    "entropy",
    "replay_prob",
    "approx_kl_live",
    "clip_fraction_live",
    "fps",
)


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def run_one(
    task: str, method: str, seed: int, frames: int, out: Path, every: int, extra: list[str], snapshot_every: int = 0
) -> dict:
    run_dir = out / "runs" / f"{method}_s{seed}"
    done = out / f"{method}_s{seed}.json"
    if done.exists() and json.loads(done.read_text()).get("frames", 0) >= frames:
        print(f"[{method} s{seed}] already at {frames} frames: kept as it is", flush=True)
        return json.loads(done.read_text())  # a sitting with no frames to go would report no episodes
    resume = (run_dir / "checkpoint.pt").exists()
    from ppod_ros.envs.arena import CAMERA_VERSION

    camera_file = out / "runs" / f"{method}_s{seed}.camera.json"  # the camera the run was trained with
    if resume:
        camera = json.loads(camera_file.read_text())["camera"] if camera_file.exists() else 1
        if camera != CAMERA_VERSION:
            raise SystemExit(
                f"[{method} s{seed}] {run_dir} was trained with arena camera {camera}, this code renders camera "
                f"{CAMERA_VERSION} (ppod_ros/envs/arena.py CAMERA_VERSION): carrying it on would mix the two; "
                "start it again with another --out, or move the run away"
            )
    else:
        camera_file.parent.mkdir(parents=True, exist_ok=True)
        camera_file.write_text(json.dumps({"camera": CAMERA_VERSION}) + "\n")
    sets = [*METHODS[method], f"seed={seed}", f"log.checkpoint_every={every}", "log.progress=false", *extra]
    if snapshot_every > 0:
        sets.append(f"log.snapshot_every={snapshot_every}")
    cmd = [
        sys.executable,
        "-m",
        "ppod_ros.tools.cli",
        "train",
        str(ROOT / "config" / f"{task}.yaml"),
        "--run-dir",
        str(run_dir),
        "--frames",
        str(frames),
        *(a for s in sets for a in ("--set", s)),
    ]
    if resume and method != "bc":
        cmd.append("--resume")
    else:  # BC again, or a run that stopped before its first checkpoint: it starts over
        cmd.append("--overwrite")
    print(f"[{method} s{seed}] {'resuming' if resume else 'starting'}: {frames} frames, load {load()}", flush=True)
    t0, load0 = time.perf_counter(), load()
    with open(out / f"{method}_s{seed}.log", "a") as log:
        code = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
    if code != 0:
        raise SystemExit(f"[{method} s{seed}] failed with exit code {code}: see {out / f'{method}_s{seed}.log'}")
    summary = json.loads((run_dir / "summary.json").read_text())
    history = summary.get("history", [])
    res = {
        "method": method,
        "seed": seed,
        "task": task,
        "frames": summary.get("frames", 0),
        "final_success": summary.get("success_rate"),
        "final_return": summary.get("mean_return"),
        "wall_s_last_sitting": time.perf_counter() - t0,
        # the training's wall time to the last update, over every sitting (the history's time goes
        # on over a resume; in runs begun before 2026-12-19 it restarted at each sitting)
        "train_time_s": history[-1].get("time") if history else None,
        "load_avg": {"start": load0, "end": load()},
        "camera": CAMERA_VERSION,
        "command": " ".join(cmd),
        "history": [{k: h.get(k) for k in KEYS if k in h} for h in history],
    }
    replay_shares(res["history"])
    (out / f"{method}_s{seed}.json").write_text(json.dumps(res, indent=1, default=float))
    print(f"[{method} s{seed}] {res['frames']} frames, success {res['final_success']}", flush=True)
    return res


def evaluate_run(task: str, method: str, seed: int, out: Path, episodes: int = 50, points: int = 4) -> dict | None:
    """The final policy on ``episodes`` unseen seeds, its paths at ``points`` snapshots and at the
    end, and a GIF of one final episode (all through ``ppod eval``)."""
    from ppod_ros.core.config import load_config
    from ppod_ros.io.bags import read_episode
    from ppod_ros.tools.buffers import buffer_table, draw, read_store
    from ppod_ros.tools.evaluate import evaluate

    run_dir = out / "runs" / f"{method}_s{seed}"
    if not any((run_dir / n).is_file() for n in ("checkpoint.pt", "bc_model.pt")):
        return None
    print(f"[{method} s{seed}] evaluating on {episodes} unseen seeds", flush=True)
    res = evaluate(
        run_dir, episodes, 10_000, video=out / f"episode_{method}_s{seed}.gif",
        trajectory=out / f"paths_{method}_s{seed}_final.png",
    )  # fmt: skip
    snaps = sorted((run_dir / "snapshots").glob("model_*.pt"))
    if snaps:
        for i in np.unique(np.linspace(0, len(snaps) - 1, points).round().astype(int)):
            f = int(snaps[i].stem.split("_")[1])
            evaluate(run_dir, 10, 10_000, weights=snaps[i], trajectory=out / f"paths_{method}_s{seed}_{f:07d}.png")
            kept = run_dir / "snapshots" / f"replay_{f:09d}"
            if kept.is_dir():  # what D_R and D_V held then (``ppod buffers``)
                store = read_store(kept)
                draw(store, buffer_table(store), out / f"buffers_{method}_s{seed}_{f:07d}.png", episodes=6)
    demo_dir = Path(load_config(ROOT / "config" / f"{task}.yaml").demo_dir)
    demos = sorted((demo_dir if demo_dir.is_absolute() else ROOT / demo_dir).glob("*.mcap"))
    episodes_shown = [read_episode(p) for p in demos]
    res["demo_lengths"] = [len(e) for e in episodes_shown]
    if "box_starts" in res:  # where the demonstrations' boxes were: the layouts the policy was shown
        res["demo_box_starts"] = [demo_boxes(e.meta) for e in episodes_shown]
    (out / f"eval_{method}_s{seed}.json").write_text(json.dumps(res, indent=1))
    print(
        f"[{method} s{seed}] eval: success {res['success_rate']:.2f}, median length {res['median_length']:.0f} "
        f"(demonstration {res['demo_lengths']})",
        flush=True,
    )
    for layout, d in res.get("success_by_boxes", {}).items():
        shown = " (the demonstration's)" if any(layout == b for b in res["demo_box_starts"]) else ""
        print(f"[{method} s{seed}]   boxes at {layout}{shown}: {d['successes']}/{d['episodes']}", flush=True)
    return res


def demo_boxes(meta: dict) -> str | None:
    """The box layout of a recorded demonstration (its env reset from its seed), as ``by_boxes`` keys it."""
    import gymnasium as gym

    import ppod_ros.envs  # noqa: F401 - registers the arenas
    from ppod_ros.tools.evaluate import box_layout, layout_key

    if "env_id" not in meta or "seed" not in meta:
        return None
    env = gym.make(meta["env_id"])
    try:
        env.reset(seed=int(meta["seed"]))
        boxes = box_layout(env.unwrapped.state())
    finally:
        env.close()
    return layout_key(boxes)


def replay_shares(history: list[dict]) -> None:
    """Each row's ``replay_share``: the replayed part of the frames played since the row before.
    The frame counters are the coordinator's, which start again at 0 when a resume rebuilds it
    (the arenas' PyBullet worlds cannot be pickled): a count below the row before's marks that."""
    prev_live, prev_rep = 0.0, 0.0
    for h in history:
        live, rep = h.get("live_frames"), h.get("replayed_frames")
        if live is None or rep is None:
            continue
        if live < prev_live or rep < prev_rep:
            prev_live, prev_rep = 0.0, 0.0
        d_live, d_rep = live - prev_live, rep - prev_rep
        h["replay_share"] = d_rep / (d_live + d_rep) if d_live + d_rep > 0 else None
        prev_live, prev_rep = live, rep


def _mean_last(history: list[dict], key: str, n: int = 20):
    vals = [h[key] for h in history[-n:] if h.get(key) is not None and h[key] == h[key]]
    return float(np.mean(vals)) if vals else None


def full_windows(history, window: int = 100):
    """The rows with a success rate over a full window: ``window`` live episodes behind them (older
    histories without the count are taken as they are)."""
    for h in history:
        s = h.get("success_rate")
        if s is None or s != s or (h.get("live_episodes") is not None and h["live_episodes"] < window):
            continue
        yield h


def frames_to(history, level: float, window: int = 100):
    """The frames at the first row whose success rate reaches ``level`` over a full window."""
    return next((h["frames"] for h in full_windows(history, window) if h["success_rate"] >= level), None)


def success_band(runs: list[dict], points: int = 101):
    """The mean, min and max success over the seeds on a common frame grid, as the paper's figures
    draw them. Each point counts only the runs that reached it, so a seed carried on further than
    the others does not hold theirs at their last value."""
    grid = np.linspace(0, max(r["frames"] for r in runs), points)
    curves = np.array(
        [
            np.interp(
                grid,
                [0.0] + [h["frames"] for h in r["history"]],
                [0.0]
                + [0.0 if h.get("success_rate") != h.get("success_rate") else h["success_rate"] for h in r["history"]],
                right=np.nan,  # past a run's last update it has no point
            )
            for r in runs
        ]
    )
    shown = ~np.isnan(curves).all(0)
    mean, lo, hi = (f(curves[:, shown], axis=0) for f in (np.nanmean, np.nanmin, np.nanmax))
    return grid[shown], mean, lo, hi


def band_label(method: str, frames: list[int]) -> str:
    """The legend entry of a band: how many seeds, and how many of them go past the shortest run
    (the band's right part counts only those, :func:`success_band`); runs within 5 % of it, which
    stop at the first update past the same budget, count as equal."""
    label = f"{method} ({len(frames)} seed{'s' if len(frames) > 1 else ''}"
    past = sum(f > 1.05 * min(frames) for f in frames)
    if past:
        label += f"; {past} past {min(frames) / 1e6:.2g} M"
    return label + ")"


def summarise(out: Path, task: str, methods, seeds) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary: dict = {"task": task, "machine": f"{platform.machine()}, {os.cpu_count()} cores", "methods": {}}
    fig, ax = plt.subplots(figsize=(7, 4.2))
    plotted = 0
    for m in methods:
        runs = [json.loads(p.read_text()) for s in seeds if (p := out / f"{m}_s{s}.json").exists()]
        if not runs:
            continue
        for r in runs:  # per update, also in files written when it was the share since the sitting's start
            replay_shares(r["history"])
        summary["methods"][m] = {
            "seeds": [r["seed"] for r in runs],
            "final_success": [r["final_success"] for r in runs],
            "frames": [r["frames"] for r in runs],
            "frames_to_0.5": [frames_to(r["history"], 0.5) for r in runs],
            "frames_to_0.9": [frames_to(r["history"], 0.9) for r in runs],
            "replay_share_last_20_updates": [_mean_last(r["history"], "replay_share") for r in runs],
            "entropy_last_20_updates": [_mean_last(r["history"], "entropy") for r in runs],
            "best_success": [max((h["success_rate"] for h in full_windows(r["history"])), default=None) for r in runs],
        }
        evals = [json.loads(p.read_text()) for s in seeds if (p := out / f"eval_{m}_s{s}.json").exists()]
        if evals:
            summary["methods"][m].update(
                eval_success=[e["success_rate"] for e in evals],
                eval_median_length=[e["median_length"] for e in evals],
                eval_mean_length=[e["mean_length"] for e in evals],
                demo_length=evals[0]["demo_lengths"],
            )
        if m == "bc":
            continue
        grid, mean, lo, hi = success_band(runs)
        (line,) = ax.plot(grid, mean, label=band_label(m, [r["frames"] for r in runs]))
        plotted += 1
        ax.fill_between(grid, lo, hi, alpha=0.2, color=line.get_color())
    ax.set_xlabel("learner frames")
    ax.set_ylabel("success (last 100 live episodes)")
    ax.set_title(task)
    ax.set_ylim(-0.02, 1.02)
    if plotted:  # BC alone has no training curve: no plot until a method with one has run
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "success.png", dpi=110)
    plt.close(fig)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="one_box_easy_mini", help="config/<task>.yaml")
    ap.add_argument("--methods", nargs="+", default=["ppod", "ppo"], choices=list(METHODS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument(
        "--frames", type=int, default=1_000_000, help="learner frames per run (a resumed run goes on to this)"
    )
    ap.add_argument("--checkpoint-every", type=int, default=5, help="updates between checkpoints")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="GROUP.KEY=VALUE")
    ap.add_argument("--snapshot-every", type=int, default=100_000, help="frames between kept policies (0: none)")
    ap.add_argument("--evaluate", action="store_true", help="then evaluate every run (50 seeds, paths, GIF)")
    ap.add_argument("--no-train", action="store_true", help="only --evaluate and summarise the runs there")
    ap.add_argument("--out", type=Path, default=None, help="default: bench/results/arena/<task>")
    args = ap.parse_args(argv)
    out = args.out or ROOT / "bench" / "results" / "arena" / args.task
    out.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        for m in args.methods:
            if not args.no_train:
                run_one(args.task, m, seed, args.frames, out, args.checkpoint_every, args.extra, args.snapshot_every)
            if args.evaluate:
                evaluate_run(args.task, m, seed, out)
    seeds = sorted({int(p.stem.split("_s")[1]) for p in out.glob("*_s*.json") if p.stem.split("_s")[1].isdigit()})
    s = summarise(out, args.task, list(METHODS), seeds)  # every run there, not only this invocation's
    print(json.dumps(s["methods"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
