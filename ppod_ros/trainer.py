"""In-process trainer: the same core objects the ROS nodes wrap, wired together with no DDS.

``ppod train CONFIG [--set group.key=value ...] [--resume]`` reads the same ``ros__parameters``
file the nodes load. The loop is the step protocol itself: the learner answers steps, each answer
goes to the slot's current source (a live env or a replayed episode), and the coordinator records
live episodes and decides each new episode's source.

Checkpoints (``run_dir/checkpoint.pt``, every ``log.checkpoint_every`` updates and at the end) hold
the model, optimiser, counters, every RNG and, when the envs can be pickled, the whole running state
(envs, sources, coordinator, in-flight steps), so ``--resume`` continues bit-identically. Envs that
cannot be pickled (Box2D, PyBullet) restart their episodes on resume; the replay store is reloaded
from ``run_dir/replay`` either way.
"""

from __future__ import annotations

import argparse
import json
import pickle
import random
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from ppod_ros.algo.checkpoint import load_checkpoint, save_checkpoint, set_rng_state
from ppod_ros.core.config import ConfigError, add_override_arguments, effective_replay, load_config, overrides_from_args
from ppod_ros.algo.learner import Learner
from ppod_ros.algo.sources import Coordinator, LiveSlot, ReplaySlot


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def set_torch_threads(cfg: dict, obs_space) -> None:
    """``torch_threads`` 0 (auto): one thread for vector observations (MLP policies, whose tiny
    matrices only lose from threading and collapse under CPU contention), torch's default for images."""
    n = int(cfg.get("torch_threads") or 0)
    if n == 0 and len(obs_space.shape) != 3:
        n = 1
    if n > 0:
        torch.set_num_threads(n)


def make_env(cfg: dict):
    import ppod_ros.envs  # noqa: F401  (registers the project's env ids)

    return gym.make(cfg["env_id"], **(cfg.get("env_kwargs") or {}))


def load_demos(store, cfg: dict, log=print) -> int:
    """Load every bag in ``demo_dir`` into D_R; returns how many were loaded."""
    from ppod_ros.core.episode import EpisodeFileError, read_episode

    demo_dir = cfg.get("demo_dir") or ""
    if not demo_dir:
        return 0
    path = Path(demo_dir)
    if not path.is_dir():
        raise ConfigError(f"demo_dir '{demo_dir}' is not a folder (make demos with `ppod demos make`)")
    n = 0
    for f in sorted(path.glob("*.mcap")) + sorted(p for p in path.iterdir() if p.is_dir() and (p / "metadata.yaml").exists()):
        try:
            ep = read_episode(f, expect_task=cfg["task"])
        except EpisodeFileError as exc:
            log(f"skipping demonstration: {exc}")
            continue
        store.add_demo(ep)
        n += 1
    return n


class Trainer:
    def __init__(self, cfg: dict, log=print):
        from ppod_ros.algo.replay import ReplayStore

        self.cfg = cfg
        self.log = log
        seed_everything(int(cfg["seed"]))
        self.run_dir = Path(cfg["run_dir"])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.n = int(cfg["num_envs"])
        self.envs = [make_env(cfg) for _ in range(self.n)]
        set_torch_threads(cfg, self.envs[0].observation_space)
        replay_cfg = effective_replay(cfg)
        replay_cfg["seed"] = int(cfg["seed"])
        self.store = ReplayStore(replay_cfg)
        self.n_demos = load_demos(self.store, cfg, log) if cfg["algo"] in ("ppod", "ppo_bc", "bc", "gail") else 0
        self.coord = self._coordinator(int(cfg["seed"]))
        self.learner = Learner(cfg, self.envs[0].observation_space, self.envs[0].action_space, self.n, logger=log)
        self.learner.on_update = self._on_update
        self.lives = [LiveSlot(env, seed=int(cfg["seed"]) * 1000 + i) for i, env in enumerate(self.envs)]
        self.sources: list = [None] * self.n
        self.msgs: dict = {}
        self.writer = None
        if cfg["log"]["tensorboard"]:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir / "tb"))
        self.history: list[dict] = []
        self._progress = None
        self.gail = None
        if cfg["algo"] == "gail":
            from ppod_ros.algo.gail import Discriminator

            if not self.store.stats().get("dr_size", self.n_demos):
                raise ConfigError("algo gail needs demonstrations (demo_dir)")
            self.gail = Discriminator(self.learner.obs_shape, self.learner.obs_dtype, self.envs[0].action_space, cfg["gail"])
            self._expert = self._expert_batch()
            self.learner.reward_transform = self._gail_rewards

    def _gail_rewards(self, storage) -> None:
        """GAIL: fit the discriminator on expert vs. this rollout's (s, a), then let its reward
        -log(1 - D(s, a)) replace the env reward in the rollout before returns are computed."""
        from ppod_ros.algo.gail import relabel_rewards

        g = self.cfg["gail"]
        T, N = storage.num_steps, storage.num_envs
        pol_obs = storage.obs.reshape(T * N, *storage.obs_shape)
        pol_act = storage.actions.reshape(T * N, storage.action_dim)
        self.gail_loss = self.gail.fit(self._expert[0], self._expert[1], pol_obs, pol_act, epochs=int(g["epochs"]), batch_size=int(g["batch_size"]))
        relabel_rewards(storage, self.gail)

    def _coordinator(self, seed: int) -> Coordinator:
        c = self.cfg
        return Coordinator(self.store, self.n, seed=seed, task=c["task"], window=int(c["log"]["window"]), add_successes=bool(c["replay"]["add_successes"]))

    # -- episodes ---------------------------------------------------------------------------
    def _start(self, slot: int):
        d = self.coord.next_source(slot)
        src = self.lives[slot] if d.kind == "live" else ReplaySlot(d.episode)
        self.sources[slot] = src
        msg = src.start()
        self.coord.observe_step(slot, msg)
        return msg

    def _expert_batch(self):
        """Stacked (obs, action) pairs of every demonstration, for the GAIL discriminator."""
        from ppod_ros.algo.bc import demo_sequences

        seqs = demo_sequences(self.store.demos(), self.learner.k)
        return np.concatenate([o for o, _ in seqs]), np.concatenate([a for _, a in seqs])

    # -- loop -------------------------------------------------------------------------------
    def run(self) -> dict:
        if not self.msgs:
            self.msgs = {s: self._start(s) for s in range(self.n)}
        t0 = time.perf_counter()
        self._open_progress()
        try:
            while not self.learner.done:
                actions = self.learner.act(self.msgs)
                msgs = {}
                for slot, a in actions.items():
                    self.coord.observe_action(slot, a)
                    src = self.sources[slot]
                    if src.done:
                        self.coord.episode_finished(slot)
                        msgs[slot] = self._start(slot)
                    else:
                        m = src.step(a)
                        self.coord.observe_step(slot, m)
                        msgs[slot] = m
                self.msgs = msgs
        finally:
            self._close_progress()
        self.save_checkpoint()
        summary = self.summary()
        summary["wall_s"] = time.perf_counter() - t0
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        if self.writer is not None:
            self.writer.close()
        return summary

    def summary(self) -> dict:
        s = self.coord.stats()
        s.update(self.learner.stats())
        s["history"] = self.history
        return s

    def _on_update(self, learner: Learner) -> None:
        s = self.coord.stats()
        row = {
            "update": learner.updates,
            "frames": learner.frames,
            "live_frames": s["live_frames"],
            "fps": learner.fps,
            "success_rate": s["success_rate"],
            "mean_return": s["mean_return"],
            "rho": s.get("rho", 0.0),
            "phi": s.get("phi", 0.0),
            "dr_size": s.get("dr_size", 0),
            "dv_size": s.get("dv_size", 0),
        }
        row.update({k: float(v) for k, v in learner.last_update_stats.items()})
        self.history.append(row)
        if self.writer is not None:
            for k, v in row.items():
                if k not in ("update", "frames") and v == v:  # skip NaN
                    self.writer.add_scalar(f"train/{k}", v, learner.frames)
        if self._progress is not None:
            self._progress.update(self._task, completed=learner.frames, stats=self._stats_text(row))
        every = int(self.cfg["log"]["checkpoint_every"])
        if every > 0 and learner.updates % every == 0:
            self.save_checkpoint()

    @staticmethod
    def _stats_text(row: dict) -> str:
        return (
            f"{row['fps']:7.0f} fps  return {row['mean_return']:8.3f}  success {row['success_rate']:5.2f}"
            f"  rho {row['rho']:.3f} phi {row['phi']:.3f}  |D_R| {row['dr_size']} |D_V| {row['dv_size']}"
        )

    def _open_progress(self):
        if not self.cfg["log"]["progress"]:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[stats]}"),
            transient=False,
        )
        self._progress.start()
        self._task = self._progress.add_task(
            f"{self.cfg['algo']} {self.cfg['task']}", total=self.learner.total_frames, completed=self.learner.frames, stats=""
        )

    def _close_progress(self):
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    # -- checkpoints ------------------------------------------------------------------------
    def save_checkpoint(self) -> Path:
        self.store.save(self.run_dir / "replay")
        try:
            world = pickle.dumps((self.envs, self.lives, self.sources, self.coord, self.msgs))
        except Exception:  # noqa: BLE001 - envs with C handles (Box2D, PyBullet) cannot be pickled
            world = None
        extra = {"gail": self.gail.state_dict()} if self.gail is not None else {}
        return save_checkpoint(self.run_dir / "checkpoint.pt", self.learner, self.history, world, **extra)

    def load_checkpoint(self) -> None:
        from ppod_ros.algo.replay import ReplayStore

        path = self.run_dir / "checkpoint.pt"
        if not path.exists():
            raise ConfigError(f"--resume: no checkpoint at {path}")
        state = load_checkpoint(path, self.learner)
        self.history = list(state.get("history", []))
        if self.gail is not None and "gail" in state:
            self.gail.load_state_dict(state["gail"])
        if state["world"] is not None:
            self.envs, self.lives, self.sources, self.coord, self.msgs = pickle.loads(state["world"])
            self.store = self.coord.store
        else:
            replay_cfg = effective_replay(self.cfg)
            replay_cfg["seed"] = int(self.cfg["seed"])
            self.store = ReplayStore.load(self.run_dir / "replay", replay_cfg)
            self.coord = self._coordinator(int(self.cfg["seed"]) + self.learner.updates)
            self.learner.drop_in_flight()  # episodes restart
            self.msgs = {}
        set_rng_state(state["rng"])


def train(cfg: dict, resume: bool = False, log=print) -> dict:
    if cfg["algo"] == "bc":
        from ppod_ros.algo.bc import train_bc

        return train_bc(cfg, log=log)
    trainer = Trainer(cfg, log=log)
    if resume:
        trainer.load_checkpoint()
    return trainer.run()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod train", description="Train in one process (no ROS) from a ros__parameters config file.")
    ap.add_argument("config", help="config/*.yaml (the same file the ROS nodes load)")
    add_override_arguments(ap)
    ap.add_argument("--resume", action="store_true", help="continue from run_dir/checkpoint.pt")
    ap.add_argument("--seed", type=int, help="shortcut for --set seed=N")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    args = ap.parse_args(argv)
    overrides = overrides_from_args(args)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.no_progress:
        overrides.append("log.progress=false")
    try:
        cfg = load_config(args.config, overrides)
        summary = train(cfg, resume=args.resume)
    except ConfigError as exc:
        print(f"ppod train: {exc}", file=sys.stderr)
        return 2
    keys = ("frames", "updates", "success_rate", "mean_return", "live_episodes", "rho", "phi", "dr_size", "dv_size", "wall_s")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=2, default=float))
    return 0
