"""``ppod eval RUN_DIR``: a trained policy on unseen seeds, in one process (SB3's ``evaluate_policy``,
rl-zoo's ``enjoy``).

    ppod eval runs/test_corridor --episodes 50 --seed 10000

The run's configuration comes from ``RUN_DIR/config.yaml`` (written by ``ppod train``) or
``RUN_DIR/launch_params.yaml`` (written by ``ppod launch``), the weights from ``checkpoint.pt`` (the
learner of any online algorithm) or ``bc_model.pt`` (BC). The policy acts on its mode unless
``--stochastic``; the episodes use seeds ``--seed, --seed + 1, ...``, which no training slot used
(those are ``seed * 1000 + k``). Prints success rate, mean return and the mean and median episode
length as JSON; ``--out FILE`` saves them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ppod_ros.core.config import ConfigError, load_config


def evaluate(run_dir: Path, episodes: int, seed: int, deterministic: bool = True, overrides=None) -> dict:
    import torch

    from ppod_ros.algo.bc import evaluate_policy
    from ppod_ros.experiment import build

    for name in ("config.yaml", "launch_params.yaml"):
        if (run_dir / name).is_file():
            cfg = load_config(run_dir / name, overrides)
            break
    else:
        raise ConfigError(
            f"{run_dir}: no config.yaml or launch_params.yaml (not a run folder of ppod train or launch?)"
        )
    weights = next((run_dir / n for n in ("checkpoint.pt", "bc_model.pt") if (run_dir / n).is_file()), None)
    if weights is None:
        raise ConfigError(f"{run_dir}: no checkpoint.pt or bc_model.pt to evaluate")
    exp = build(cfg, log=lambda text: None)
    learner = exp.learner(1)
    state = torch.load(weights, weights_only=False)
    learner.model.load_state_dict(state["learner"]["model"] if "learner" in state else state["model"])
    env = exp.env()
    try:
        res = evaluate_policy(learner, env, episodes, seed, cfg.replay.success_threshold, deterministic)
    finally:
        env.close()
    res.update(run_dir=str(run_dir), weights=weights.name, task=cfg.task, seed=seed, deterministic=deterministic)
    if "learner" in state:
        res["trained_frames"] = state["learner"]["frames"]
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod eval", description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path, help="a run folder of ppod train or ppod launch")
    ap.add_argument("--episodes", type=int, default=50, help="episodes to run (default 50)")
    ap.add_argument("--seed", type=int, default=10_000, help="seed of the first episode (default 10000)")
    ap.add_argument("--stochastic", action="store_true", help="sample actions instead of taking the mode")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="GROUP.KEY=VALUE",
        help="override a parameter of the run's config, e.g. --set env_kwargs.max_steps=50",
    )
    ap.add_argument("--out", type=Path, help="also write the result to this JSON file")
    args = ap.parse_args(argv)
    try:
        res = evaluate(args.run_dir, args.episodes, args.seed, not args.stochastic, args.overrides)
    except ConfigError as exc:
        print(f"ppod eval: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0
