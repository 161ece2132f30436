"""Do the speed levers change what is learned? A fixed-seed short run, before and after, compared.

    .venv/bin/python bench/same_learning.py --baseline /tmp/before     # /tmp/before: a worktree of the
                                                                      # commit before the speed work

Each run is ``ppod train`` of ``--config`` (default one_box_easy_mini, 3 updates) with the same
seed, in a fresh process, and the script compares every update's losses with the baseline's:

* ``baseline``: the other checkout's code (``--baseline``);
* ``pure_speed``: this checkout with the levers that must not change a single number: the
  allocator settings, libgomp's spin count, the frame-stack copy, and the envs in two worker
  processes (``env_processes=2``); the CNN in one pass and ``nn.GRU``, as in the baseline.
  Expected: bit for bit the baseline's losses.
* ``all``: this checkout as shipped: also the CNN in chunks and ``masked_gru`` (the GRU with its
  own backward pass), which compute the same functions in another order. Expected: the first
  update's losses equal to float round-off (the same rollout, the same minibatches); after that
  the policies differ by round-off, the sampled actions eventually differ, and the runs are two
  samples of the same process rather than one run.

Prints the losses side by side and the largest differences; saves ``bench/results/same_learning.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("loss", "policy_loss", "value_loss", "entropy", "approx_kl")


def worker(config: str, frames: int, fast: bool, extra: list[str]) -> dict:
    sys.path.insert(0, os.getcwd())  # the checkout the run is for (this one or the baseline)
    from ppod_ros.algo import models
    from ppod_ros.core.config import load_config
    from ppod_ros.trainer import train

    models.CnnGruActorCritic.fast_gru = fast
    if not fast:
        models.CnnGruActorCritic.encode_chunk_bytes = 1 << 62
    sets = [
        "log.tensorboard=false",
        "log.progress=false",
        "log.checkpoint_every=0",
        f"run_dir=/tmp/same_learning/{os.getpid()}",
        f"total_frames={frames}",
        *extra,
    ]
    summary = train(load_config(config, sets), log=lambda s: None)
    return {"history": [{k: row[k] for k in KEYS if k in row} for row in summary["history"]]}


def run(name: str, tree: Path, args, fast: bool, extra: list[str]) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--config", args.config]
    cmd += ["--frames", str(args.frames), *(["--fast"] if fast else []), *[a for e in extra for a in ("--set", e)]]
    env = dict(os.environ)
    env.pop("GOMP_SPINCOUNT", None)
    if tree != args.baseline:
        env["GOMP_SPINCOUNT"] = "1000"  # what `ppod` sets (ppod_ros/tools/cli.py)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{name} failed:\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["wall_s"] = time.perf_counter() - t0
    print(f"[{name}] {len(out['history'])} updates in {out['wall_s']:.0f} s", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, help="the checkout to compare with")
    ap.add_argument("--config", default="config/one_box_easy_mini.yaml")
    ap.add_argument("--frames", type=int, default=3 * 2048)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "same_learning.json")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--fast", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--set", dest="extra", action="append", default=[], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.config, args.frames, args.fast, args.extra)))
        return 0
    if args.baseline is None:
        ap.error("--baseline is required")
    args.baseline = args.baseline.resolve()
    runs = {
        "baseline": run("baseline", args.baseline, args, False, []),
        "pure_speed": run("pure_speed", ROOT, args, False, ["env_processes=2"]),
        "all": run("all", ROOT, args, True, []),
    }
    base = runs["baseline"]["history"]
    result: dict = {"config": args.config, "frames": args.frames, "runs": runs, "max_abs_diff": {}}
    for name in ("pure_speed", "all"):
        hist = runs[name]["history"]
        diffs = [max(abs(a[k] - b[k]) for k in KEYS if k in a) for a, b in zip(base, hist)]
        result["max_abs_diff"][name] = diffs
        result[f"{name}_bit_identical"] = all(a == b for a, b in zip(base, hist)) and len(base) == len(hist)
        print(
            f"{name}: largest loss difference per update {[f'{d:.3g}' for d in diffs]}; "
            f"bit for bit: {result[f'{name}_bit_identical']}"
        )
    for u, row in enumerate(base):
        print(
            f"update {u + 1}: "
            + ", ".join(
                f"{k} {row[k]:.6f} / {runs['pure_speed']['history'][u][k]:.6f} / {runs['all']['history'][u][k]:.6f}"
                for k in ("loss", "value_loss")
            )
            + "   (baseline / pure_speed / all)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
