"""``ppod eval RUN_DIR``: a trained policy on unseen seeds, in one process (SB3's ``evaluate_policy``,
rl-zoo's ``enjoy``).

    ppod eval runs/test_corridor --episodes 50 --seed 10000
    ppod eval runs/one_box_easy_mini --video ep.gif --trajectory paths.png
    ppod eval runs/one_box_easy_mini --weights runs/one_box_easy_mini/snapshots/model_000200704.pt

The run's configuration comes from ``RUN_DIR/config.yaml`` (written by ``ppod train``) or
``RUN_DIR/launch_params.yaml`` (written by ``ppod launch``), the weights from ``checkpoint.pt``
(the learner of any online algorithm) or ``bc_model.pt`` (BC). The policy acts on its mode
(``--deterministic``, the default, as in SB3's ``evaluate_policy``) unless ``--stochastic``; the
episodes use seeds ``--seed, --seed + 1, ...``, which should be none a training slot began with
(``seed * 1000 + k``): any that is, is warned about and listed (``seeds_trained_on``). Prints
success rate, mean return, the mean and median episode length and how the episodes ended
(``endings``: success, failed, time_limit) as JSON; ``--out FILE`` saves them.
``--weights`` evaluates another file of the run instead (a snapshot kept with
``log.snapshot_every``: the policy at that point of training). On arena tasks the JSON also has
each episode's box positions (``box_starts``) and the success per box layout
(``success_by_boxes``): whether the policy solves layouts its demonstration did not show.

Pictures: ``--video PATH`` saves the first episode as the policy saw it (camera tasks), a GIF for
``.gif``, else a strip of 10 frames (PNG); ``--trajectory PATH`` draws the paths of the first
``--trajectory-episodes`` episodes on the arena's floor plan, with their height profile (arena
tasks; the paper's Figure S1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ppod_ros.core.config import ConfigError, add_set_argument, apply_overrides, load_config


class Recorder:
    """Keeps what ``--video`` and ``--trajectory`` need while the episodes run, and on arena tasks
    where each episode's boxes started (:func:`by_boxes`)."""

    def __init__(self, video: bool, trajectories: int):
        self.video, self.trajectories = video, trajectories
        self.frames: list = []
        self.states: list[list[dict]] = []
        self.box_starts: list[list[list[float]] | None] = []

    def __call__(self, i: int, env, obs) -> None:
        import numpy as np

        if i == len(self.box_starts):  # the episode's first observation, right after its reset
            state = getattr(env.unwrapped, "state", None)
            self.box_starts.append(box_layout(state()) if callable(state) else None)

        if self.video and i == 0:
            o = np.asarray(obs)
            if o.ndim != 3 or o.dtype != np.uint8:
                raise ConfigError(f"--video needs a camera task (uint8 H x W x C frames); this one observes {o.shape}")
            self.frames.append(o.copy())
        if i < self.trajectories:
            state = getattr(env.unwrapped, "state", None)
            if not callable(state):
                raise ConfigError("--trajectory needs an arena task (its simulator state has the agent's position)")
            if i == len(self.states):
                self.states.append([])
            self.states[i].append(state())


def box_layout(state: dict):
    """An arena state's boxes as floor-plan (x, z) pairs (PyBullet's x, y), sorted: a layout,
    whatever the boxes' order; ``None`` for a state without boxes."""
    import numpy as np

    boxes = state.get("box_pos")
    return None if boxes is None else sorted(np.round(np.asarray(boxes)[:, :2], 1).tolist())


def layout_key(boxes) -> str:
    """``[[5.0, 5.0], [15.0, 15.0]]`` -> ``"(5, 5); (15, 15)"``: a box layout as :func:`by_boxes` names it."""
    return "; ".join(f"({x:g}, {z:g})" for x, z in boxes)


def by_boxes(box_starts, successes) -> dict[str, dict]:
    """Success per box layout: ``{"(5, 5)": {"episodes": 12, "successes": 11}, ...}``; for
    tasks whose boxes vary (``one_box_hard``, ``two_boxes_easy``) this says whether the policy
    solves the layouts the demonstration did not show."""
    out: dict[str, dict] = {}
    for boxes, ok in zip(box_starts, successes):
        if boxes is None:
            continue
        d = out.setdefault(layout_key(boxes), {"episodes": 0, "successes": 0})
        d["episodes"] += 1
        d["successes"] += int(bool(ok))
    return dict(sorted(out.items()))


def save_video(frames, path: Path, scale: int = 4) -> Path:
    """A GIF (``.gif``) of the frames, or a strip of 10 of them evenly spaced (any other suffix: PNG)."""
    import numpy as np
    from PIL import Image

    big = [np.kron(f, np.ones((scale, scale, 1), dtype=np.uint8)) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imgs = [Image.fromarray(f) for f in big]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=66, loop=0)
    else:
        idx = np.linspace(0, len(big) - 1, min(10, len(big))).round().astype(int)
        tiles = [np.pad(big[i], ((0, 0), (0, 4), (0, 0)), constant_values=255) for i in idx]
        Image.fromarray(np.concatenate(tiles, axis=1)[:, :-4]).save(path)
    return path


def trained_seeds(cfg, seed: int, episodes: int) -> list[int]:
    """The seeds of ``seed, ..., seed + episodes - 1`` that began a training slot's first episode
    (``cfg.seed * 1000 + k``): their starts are not unseen."""
    from ppod_ros.algo.sources import live_seeds

    return sorted(set(live_seeds(cfg, range(cfg.num_envs)).values()) & set(range(seed, seed + episodes)))


def evaluate(
    run_dir: Path,
    episodes: int,
    seed: int,
    deterministic: bool = True,
    overrides=None,
    weights: Path | None = None,
    video: Path | None = None,
    trajectory: Path | None = None,
    trajectory_episodes: int = 10,
) -> dict:
    from ppod_ros.algo.bc import evaluate_policy
    from ppod_ros.experiment import build

    for name in ("config.yaml", "launch_params.yaml"):
        if (run_dir / name).is_file():
            # the folder named here is the run's, wherever its config says it was trained
            cfg = apply_overrides(load_config(run_dir / name, overrides), {"run_dir": str(run_dir)})
            break
    else:
        raise ConfigError(
            f"{run_dir}: no config.yaml or launch_params.yaml (not a run folder of ppod train or launch?)"
        )
    exp = build(cfg, log=lambda text: None)
    learner = exp.learner(1, policy_only=True)  # acting only: a GAIL run's demonstrations are not needed
    if weights is not None and not weights.is_file():
        raise ConfigError(f"--weights {weights}: no such file")
    state = exp.load_policy(learner, weights)
    weights = state["path"]
    rec = Recorder(video is not None, trajectory_episodes if trajectory is not None else 0)
    env = exp.env()
    try:
        res = evaluate_policy(learner, env, episodes, seed, cfg.replay.success_threshold, deterministic, observer=rec)
    finally:
        env.close()
    res.update(run_dir=str(run_dir), weights=str(weights), task=cfg.task, seed=seed, deterministic=deterministic)
    seen = trained_seeds(cfg, seed, episodes)
    if seen:
        res["seeds_trained_on"] = seen
    if any(b is not None for b in rec.box_starts):
        res["box_starts"] = rec.box_starts
        res["success_by_boxes"] = by_boxes(rec.box_starts, res["successes"])
    frames = state["learner"]["frames"] if "learner" in state else state.get("frames")
    if frames is not None:
        res["trained_frames"] = int(frames)
    if video is not None:
        res["video"] = str(save_video(rec.frames, video))
    if trajectory is not None:
        from ppod_ros.envs.arena_tools import paths_figure

        shown = res["successes"][: len(rec.states)]
        title = f"{sum(shown)}/{len(shown)} successes" + (f", {frames} frames" if frames is not None else "")
        res["trajectory"] = str(paths_figure(cfg.task, rec.states, title, trajectory, successes=shown))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod eval", description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path, help="a run folder of ppod train or ppod launch")
    ap.add_argument("--episodes", type=int, default=50, help="episodes to run (default 50)")
    ap.add_argument("--seed", type=int, default=10_000, help="seed of the first episode (default 10000)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--deterministic", action="store_true", help="act on the policy's mode (the default)")
    mode.add_argument("--stochastic", action="store_true", help="sample actions instead of taking the mode")
    add_set_argument(ap, "env_kwargs.max_steps=50", "a parameter of the run's config")
    ap.add_argument("--weights", type=Path, help="evaluate this file instead (e.g. RUN_DIR/snapshots/model_*.pt)")
    ap.add_argument("--video", type=Path, metavar="PATH", help="save the first episode: .gif, or a PNG strip")
    ap.add_argument("--trajectory", type=Path, metavar="PATH", help="save the episodes' paths (arena tasks), PNG")
    ap.add_argument("--trajectory-episodes", type=int, default=10, help="episodes drawn by --trajectory (10)")
    ap.add_argument("--out", type=Path, help="also write the result to this JSON file")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        print("ppod eval: --episodes must be at least 1", file=sys.stderr)
        return 2
    try:
        if args.out is not None:  # before the episodes run, not after
            args.out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"ppod eval: --out {args.out}: {exc}", file=sys.stderr)
        return 2
    try:
        res = evaluate(
            args.run_dir,
            args.episodes,
            args.seed,
            not args.stochastic,
            args.overrides,
            args.weights,
            args.video,
            args.trajectory,
            args.trajectory_episodes,
        )
    except ConfigError as exc:
        print(f"ppod eval: {exc}", file=sys.stderr)
        return 2
    if res.get("seeds_trained_on"):
        seen = res["seeds_trained_on"]
        print(
            f"ppod eval: warning: seeds {seen[0]}..{seen[-1]} ({len(seen)}) began training episodes of this run "
            f"(seed {res['seed']} onwards is not unseen; seeds_trained_on in the result)",
            file=sys.stderr,
        )
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0
