"""How good the shipped sparse LunarLander demonstrations are: the demonstrators' success rate, the
demos' lengths, and how well behaviour cloning does on each set.

    .venv/bin/python bench/demo_quality.py             # -> bench/results/demo_quality.json (~2 min)

Two demonstrators (``ppod_ros/envs/scripted.py``): gymnasium's LunarLander heuristic (the scripted
demos, ``ppod_ros/data/demos/sparse_lunar_lander``) and ``HumanLike`` around it (2-step reaction
delay, lapses; ``ppod demos make sparse_lunar_lander --demonstrator human``, in
``.../sparse_lunar_lander_human``). For each: its success over seeds 0..``--episodes``-1, the
lengths of its 10 shipped demos, and ``ppod train config/sparse_lunar_lander.yaml --set algo=bc``
on those demos for ``--seeds``, each evaluated on ``--eval`` live episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SETS = {"scripted": "sparse_lunar_lander", "human_like": "sparse_lunar_lander_human"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100, help="seeds each demonstrator is run on")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="BC seeds")
    ap.add_argument("--eval", type=int, default=100, help="live episodes per BC evaluation")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "demo_quality.json"))
    args = ap.parse_args(argv)

    import gymnasium as gym

    import ppod_ros.envs  # noqa: F401
    from ppod_ros.envs.scripted import HUMAN_LIKE, lunar_lander_heuristic, lunar_lander_human, record_episode
    from ppod_ros.io.bags import read_episode

    env = gym.make("ppod_ros/SparseLunarLander-v0")
    controllers = {"scripted": lunar_lander_heuristic, "human_like": lunar_lander_human(seed=0)}
    result: dict = {"human_like_settings": HUMAN_LIKE, "load_avg_start": list(os.getloadavg()), "sets": {}}
    with tempfile.TemporaryDirectory(prefix="ppod_demo_quality_") as tmp:
        for name, folder in SETS.items():
            eps = [record_episode(env, controllers[name], s, "sparse_lunar_lander") for s in range(args.episodes)]
            demos = sorted((REPO / "ppod_ros" / "data" / "demos" / folder).glob("*.mcap"))
            lengths = [len(read_episode(p)) for p in demos]
            bc = []
            for seed in args.seeds:
                run = Path(tmp) / f"{name}_{seed}"
                cmd = [sys.executable, "-m", "ppod_ros.tools.cli", "train", "config/sparse_lunar_lander.yaml"]
                cmd += ["--run-dir", str(run), "--no-progress", "--set", "algo=bc", "--set", f"seed={seed}"]
                cmd += ["--set", f"demo_dir=ppod_ros/data/demos/{folder}", "--set", f"bc.eval_episodes={args.eval}"]
                cmd += ["--set", "log.tensorboard=false"]
                subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
                bc.append(float(json.loads((run / "summary.json").read_text())["success_rate"]))
            row = {
                "demo_dir": f"ppod_ros/data/demos/{folder}",
                "demonstrator_success": float(np.mean([e.success for e in eps])),
                "demonstrator_mean_length": float(np.mean([len(e) for e in eps])),
                "demo_lengths": lengths,
                "bc_success": bc,
                "bc_success_mean": float(np.mean(bc)),
            }
            result["sets"][name] = row
            print(
                f"{name:10s} demonstrator success {row['demonstrator_success']:.2f} over {args.episodes} seeds; "
                f"demos {np.mean(lengths):.0f} steps on average; BC success {', '.join(f'{b:.2f}' for b in bc)} "
                f"(mean {row['bc_success_mean']:.2f})",
                flush=True,
            )
    env.close()
    result["load_avg_end"] = list(os.getloadavg())
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
