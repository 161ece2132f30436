"""Our in-process PPO vs Stable-Baselines3 PPO on dense LunarLander-v3, same hyper-parameters.

    make bench            # installs the optional [bench] extra (stable-baselines3)
    .venv/bin/python bench/ppo_vs_sb3.py --steps 1000000 --seeds 0

Both use SB3's PPO defaults: 8 envs, n_steps 2048, batch 64 (256 minibatches), 10 epochs, lr 3e-4,
gamma 0.99, GAE 0.95, clip 0.2, tanh 64x64 separate policy/value nets, advantage normalisation.
They run one after the other in this invocation with the same torch thread count, so their steps/s
are comparable. Final mean return: mean over 100 deterministic-free (stochastic) evaluation
episodes of the final policy, plus the training curve's last 100 episodes. Results go to
bench/results/ppo_vs_sb3.json and are printed as a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def evaluate(policy_fn, episodes: int, seed: int) -> float:
    env = gym.make("LunarLander-v3")
    rets = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(policy_fn(obs))
            ret += r
            done = term or trunc
        rets.append(ret)
    return float(np.mean(rets))


def run_ours(steps: int, seed: int) -> dict:
    from ppod_ros.core.config import load_config
    from ppod_ros.trainer import Trainer

    cfg = load_config(
        ROOT / "config" / "lunar_lander.yaml",
        [
            f"total_frames={steps}",
            f"seed={seed}",
            f"run_dir=runs/bench_ours_{seed}",
            "log.progress=false",
            "log.tensorboard=false",
            "log.checkpoint_every=0",
        ],
    )
    tr = Trainer(cfg, log=lambda *_: None)
    t0 = time.perf_counter()
    summary = tr.run()
    wall = time.perf_counter() - t0
    model = tr.learner.model

    def pol(obs):
        with torch.no_grad():
            a, _, _, _ = model.act(
                torch.as_tensor(obs[None], dtype=torch.float32), model.initial_state(1), torch.ones(1)
            )
        return int(a[0, 0])

    return {
        "steps": tr.learner.frames,
        "wall_s": wall,
        "steps_per_s": tr.learner.frames / wall,
        "train_mean_return_last100": summary["mean_return"],
        "eval_mean_return": evaluate(pol, 100, 50_000),
    }


def run_sb3(steps: int, seed: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.monitor import Monitor  # noqa: F401

    venv = make_vec_env("LunarLander-v3", n_envs=8, seed=seed)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=2048,
        batch_size=64,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    buf = [ep["r"] for ep in model.ep_info_buffer]
    return {
        "steps": int(model.num_timesteps),
        "wall_s": wall,
        "steps_per_s": model.num_timesteps / wall,
        "train_mean_return_last100": float(np.mean(buf)) if buf else float("nan"),
        "eval_mean_return": evaluate(lambda o: int(model.predict(o, deterministic=False)[0]), 100, 50_000),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads for both (default 1)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "ppo_vs_sb3.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for seed in args.seeds:
        ours = run_ours(args.steps, seed)
        print(f"seed {seed} ours: {ours}", flush=True)
        sb3 = run_sb3(args.steps, seed)
        print(f"seed {seed} sb3:  {sb3}", flush=True)
        rows.append(
            {"seed": seed, "ours": ours, "sb3": sb3, "ratio_steps_per_s": ours["steps_per_s"] / sb3["steps_per_s"]}
        )
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s)",
        "steps": args.steps,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(
        "\n| seed | ours steps/s | SB3 steps/s | ratio | ours eval return | SB3 eval return |"
        "\n|---|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['seed']} | {r['ours']['steps_per_s']:.0f} | {r['sb3']['steps_per_s']:.0f} | "
            f"{r['ratio_steps_per_s']:.2f} | {r['ours']['eval_mean_return']:.1f} | {r['sb3']['eval_mean_return']:.1f} |"
        )


if __name__ == "__main__":
    main()
