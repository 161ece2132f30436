"""One factory for every process: the in-process trainer and the three nodes build from here.

:func:`build` turns a :class:`~ppod_ros.core.config.Config` into an :class:`Experiment`, which makes
the parts each process needs, each from its own config group and the algorithm's registry entry:

=========================  ==================================================  ====================
part                       made by                                             used by
=========================  ==================================================  ====================
env (gymnasium)            :meth:`Experiment.env`                              trainer, sim_node
replay store (D_R, D_V)    :meth:`Experiment.store` (demos or a saved store)   trainer, replay_node
coordinator (schedule)     :meth:`Experiment.coordinator`                      trainer, replay_node
learner (model, PPO, GAIL) :meth:`Experiment.learner`                          trainer, learner_node
run logger                 :meth:`Experiment.run_logger`                       trainer, learner_node
=========================  ==================================================  ====================

Nothing is assembled anywhere else, so a config key means the same thing with and without ROS.
"""

from __future__ import annotations

import ctypes
import json
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from ppod_ros.algo.replay import INDEX_NAME, ReplayStore
from ppod_ros.algo.sources import Coordinator
from ppod_ros.core.config import Config, ConfigError, effective_replay
from ppod_ros.core.episode import Episode
from ppod_ros.core.registry import Algorithm, algorithm
from ppod_ros.io.bags import EpisodeFileError, episode_bags, read_episode
from ppod_ros.io.files import atomic_write

if TYPE_CHECKING:  # torch is imported by the parts that use it: the sim and replay nodes never load it
    from ppod_ros.algo.bc import PolicyServer
    from ppod_ros.algo.learner import Learner

Log = Callable[[str], None]

#: the learner's checkpoint in ``run_dir`` (``ppod train`` and ``learner_node`` write the same file)
CHECKPOINT_NAME = "checkpoint.pt"


#: what a run writes into ``run_dir`` (``ppod train`` and ``ppod launch``'s nodes): what ``--overwrite`` removes
RUN_OUTPUTS = (
    CHECKPOINT_NAME,
    "replay",
    "summary.json",
    "bc_model.pt",
    "tb",
    "snapshots",
    "logs",
    "config.yaml",
    "launch_params.yaml",
)
#: the files that say a run was trained in ``run_dir``: its checkpoint, its saved store, its result, BC's model
RUN_MARKERS = (CHECKPOINT_NAME, "replay/index.json", "summary.json", "bc_model.pt")


def claim_run_dir(run_dir, *, resume: bool, overwrite: bool, resume_flag: str = "--resume") -> list[str]:
    """Make ``run_dir`` this run's before anything is written there. A folder holding an earlier run
    (:data:`RUN_MARKERS`) is refused (``ConfigError`` saying the ways on) unless the run resumes it or
    ``overwrite`` asks to replace it. Replacing removes that run's outputs (:data:`RUN_OUTPUTS`, and
    the ``.<name>.tmp`` files of an interrupted atomic write), and only in a folder that holds
    nothing else: ``--run-dir ~`` with ``--overwrite`` is refused, not emptied of ``logs/``. Returns
    the names removed."""
    import shutil

    if resume and overwrite:
        raise ConfigError(f"{resume_flag} continues the run in run_dir and --overwrite replaces it: choose one")
    run_dir = Path(run_dir)
    found = [m for m in RUN_MARKERS if (run_dir / m).exists()]
    if not found or resume:
        return []
    if not overwrite:
        raise ConfigError(
            f"run_dir {run_dir} holds a run already ({', '.join(found)}): {resume_flag} continues it, "
            f"--overwrite replaces it, --set run_dir=DIR starts another beside it"
        )
    temps = {f".{name}.tmp" for name in RUN_OUTPUTS}
    others = sorted(p.name for p in run_dir.iterdir() if p.name not in RUN_OUTPUTS and p.name not in temps)
    if others:
        raise ConfigError(
            f"run_dir {run_dir} holds more than a run ({', '.join(others[:5])}"
            f"{' ...' if len(others) > 5 else ''}): --overwrite removes only a folder's run; "
            "remove the run by hand, or --set run_dir=DIR for a new folder"
        )
    removed = []
    for p in sorted(run_dir.iterdir()):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(p.name)
    return removed


def torch_threads(cfg: Config, obs_space: gym.spaces.Space, shares_machine: bool) -> int | None:
    """The torch intra-op thread count; ``None`` keeps torch's default.

    ``torch_threads`` > 0 wins. Auto: one thread for vector observations (an MLP's tiny matrices
    only lose from threading and collapse under CPU contention), and one thread when the learner
    shares a small machine with the sim and replay processes (its intra-op threads then spin against
    them: a 64x64 MLP forward was measured 30x slower); torch's default otherwise.
    """
    if cfg.torch_threads > 0:
        return cfg.torch_threads
    if len(obs_space.shape or ()) != 3:
        return 1
    if shares_machine and (os.cpu_count() or 1) <= 4:
        return 1
    return None


def tune_allocator() -> bool:
    """Keep freed memory in glibc's heap for reuse instead of returning it to the kernel.

    glibc serves an allocation above its mmap threshold with a fresh mapping and unmaps it on
    free, and trims the heap's free top beyond 128 KB. A PPO update of a camera task allocates and
    frees hundreds of megabytes per minibatch, so by default every pass faults in and zeroes new
    pages: 10 M page faults and 29 s of system time in a 66 s update of one_box_easy
    (``bench/update_speed.py``; 0.6 M and 2.6 s in 50 s with this and the CNN in chunks). With the
    threshold fixed at its maximum (32 MB; the model's frame chunks stay below it) and the trim
    threshold at 1 GiB, the memory is reused. Returns whether it applied (glibc only)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(mallopt(m_mmap_threshold, 32 << 20)) and bool(mallopt(m_trim_threshold, 1 << 30))


def update_threads(cfg: Config, obs_space: gym.spaces.Space) -> int | None:
    """The torch intra-op thread count during the PPO update; ``None``: the acting count.

    ``torch_update_threads`` > 0 wins. Auto: every core for camera observations, since every slot
    waits for the update (the sims and the replay node are idle then, so its threads spin against
    nobody); the acting count for vector observations.
    """
    if cfg.torch_update_threads > 0:
        return cfg.torch_update_threads
    if len(obs_space.shape or ()) != 3:
        return None
    return os.cpu_count() or None


def make_env(cfg: Config) -> gym.Env:
    """``gymnasium.make`` of the configured env (the project's ids registered first)."""
    import ppod_ros.envs  # noqa: F401  (registers the project's env ids)

    try:
        return gym.make(cfg.env_id, **cfg.env_kwargs)
    except gym.error.Error as exc:  # an unknown id or version: one line, not gymnasium's traceback
        raise ConfigError(f"env_id '{cfg.env_id}': {exc}") from None
    except TypeError as exc:  # a keyword the env does not take
        raise ConfigError(f"env_kwargs {cfg.env_kwargs} for '{cfg.env_id}': {exc}") from None


def demo_bags(demo_dir: str) -> list[Path]:
    """The episode bags in ``demo_dir``: ``*.mcap`` files and bag folders."""
    path = Path(demo_dir)
    if not path.is_dir():
        raise ConfigError(f"demo_dir '{demo_dir}' is not a folder (make demos with `ppod demos make`)")
    return episode_bags(path)


@dataclass
class Experiment:
    """Everything one run needs to know, and the factory of its parts."""

    cfg: Config
    algo: Algorithm
    obs_space: gym.spaces.Space
    action_space: gym.spaces.Space
    log: Log = print
    shares_machine: bool = False
    seed_torch: bool = True
    _demos: list[Episode] | None = field(default=None, repr=False)
    _torch_ready: bool = field(default=False, repr=False)

    # -- parts ---------------------------------------------------------------------------------
    def env(self) -> gym.Env:
        return make_env(self.cfg)

    def demos(self) -> list[Episode]:
        """The demonstrations in ``demo_dir`` that fit this task: a bag for another task or with
        observations of another shape is rejected with a message naming the file."""
        cfg = self.cfg
        if not cfg.demo_dir:
            return []
        if self._demos is not None:
            return list(self._demos)
        bags = demo_bags(cfg.demo_dir)
        out = []
        for f in bags:
            try:
                ep = read_episode(f, expect_task=cfg.task)
            except EpisodeFileError as exc:
                self.log(f"rejected demonstration: {exc}")
                continue
            if tuple(ep.obs.shape[1:]) != tuple(self.obs_space.shape or ()):
                self.log(
                    f"rejected demonstration {f}: observations {tuple(ep.obs.shape[1:])}, "
                    f"the env has {tuple(self.obs_space.shape or ())}"
                )
                continue
            out.append(ep)
        if bags and not out:
            self.log(f"none of the {len(bags)} bags in {cfg.demo_dir} is usable for task '{cfg.task}'")
        self._demos = out
        return list(out)

    def store(self, resume: bool = False) -> ReplayStore:
        """D_R and D_V: the store saved in ``run_dir/replay`` when resuming and one was saved, else a
        fresh one holding the demonstrations (if the algorithm loads them)."""
        cfg = self.cfg
        replay = effective_replay(cfg)
        directory = self.store_dir
        if resume and (directory / INDEX_NAME).exists():
            store = ReplayStore.load(directory, replay, seed=cfg.seed)
            self.log(f"resumed the replay store from {directory}")
            return store
        if resume:
            self.log(f"resume: nothing saved in {directory} yet, starting from the demonstrations")
        store = ReplayStore(replay, seed=cfg.seed)
        if self.algo.bc_on_replays and replay.phi > 0:
            self.log(
                f"note: {self.algo.name} with replay.phi {replay.phi:g}: D_V's failures are replayed and "
                f"cloned too (the paper's PPO+BC replays the demonstrations only: --set replay.phi=0)"
            )
        if self.algo.loads_demos:
            for ep in self.demos():
                store.add_demo(ep)
        if self.algo.needs_demos and not store.demos():
            where = f"no usable bag in demo_dir '{self.cfg.demo_dir}'" if self.cfg.demo_dir else "demo_dir is empty"
            raise ConfigError(
                f"algo {self.algo.name} learns from demonstrations, but {where} "
                f"(make them with `ppod demos make`, or use algo ppo)"
            )
        return store

    def coordinator(self, store: ReplayStore, num_slots: int, seed: int | None = None) -> Coordinator:
        """The per-slot schedule and recorders. A saved store (the replay node's or the trainer's)
        carries the source-choice RNG and the live-play record (:meth:`Coordinator.persist`): the
        schedule, the success window and the live-play counts then go on where they stopped."""
        cfg = self.cfg
        coord = Coordinator(
            store,
            num_slots,
            seed=cfg.seed if seed is None else seed,
            task=cfg.task,
            window=cfg.log.window,
            add_successes=cfg.replay.add_successes,
        )
        coord.restore()
        return coord

    def _torch(self) -> None:
        """Seed torch and set its threads, once, before the first part that uses it (nothing before
        touches torch's RNG, so the stream is the one a seed at start would give)."""
        if self._torch_ready:
            return
        import torch

        if self.seed_torch:
            torch.manual_seed(self.cfg.seed)
        n = torch_threads(self.cfg, self.obs_space, self.shares_machine)
        if n is not None:
            torch.set_num_threads(n)
        if len(self.obs_space.shape or ()) == 3:  # camera tasks: large frame tensors
            tune_allocator()
        self._torch_ready = True

    def learner(self, num_slots: int, logger: Log | None = None, policy_only: bool = False) -> Learner:
        """The policy, rollout storage and update; for GAIL with the discriminator's reward wired in,
        unless ``policy_only`` (a trained policy that only acts: no discriminator, no demonstrations)."""
        from ppod_ros.algo.learner import Learner

        self._torch()
        cfg = self.cfg
        learner = Learner(
            self.obs_space,
            self.action_space,
            num_slots,
            model=cfg.model,
            ppo=cfg.ppo,
            total_frames=cfg.total_frames,
            bc_on_replays=self.algo.bc_on_replays,
            logger=logger,
            update_threads=update_threads(cfg, self.obs_space),
        )
        if self.algo.reward == "gail" and not policy_only:
            learner.reward_transform = self._gail_reward(learner)
        return learner

    def cloned_policy(self, logger: Log | None = None) -> tuple[Learner, list[float], int]:
        """BC: a policy fitted on the demonstrations only; returns it (in a one-slot learner, for
        its model and frame stack), the loss per minibatch and the number of demonstrations."""
        from ppod_ros.algo.bc import fit_bc

        demos = self.store().demos()
        learner = self.learner(1, logger=logger)
        b = self.cfg.bc
        return learner, fit_bc(learner, demos, b.epochs, b.lr, b.batch_size, self.cfg.seed), len(demos)

    def policy_server(self, num_slots: int, learner: Learner, episodes: int | None = None) -> PolicyServer:
        """A fixed policy served through the step protocol for ``episodes`` episodes (default
        ``bc.eval_episodes``; 0: until stopped)."""
        from ppod_ros.algo.bc import PolicyServer

        n = self.cfg.bc.eval_episodes if episodes is None else episodes
        return PolicyServer(learner.model, learner.k, num_slots, n, self.cfg.replay.success_threshold)

    def _gail_reward(self, learner: Learner):
        from ppod_ros.algo.bc import demo_sequences
        from ppod_ros.algo.gail import Discriminator, GailReward

        demos = self.demos()
        if not demos:
            raise ConfigError(f"algo {self.algo.name} needs demonstrations (demo_dir)")
        seqs = demo_sequences(demos, learner.k)
        disc = Discriminator(learner.obs_shape, learner.obs_dtype, self.action_space, self.cfg.gail)
        return GailReward(
            disc, np.concatenate([o for o, _ in seqs]), np.concatenate([a for _, a in seqs]), self.cfg.gail
        )

    def save_checkpoint(self, learner: Learner, history: list, world: bytes | None = None) -> Path:
        """``run_dir/checkpoint.pt``: the learner, every RNG, the history, GAIL's discriminator and,
        in process, the pickled running world when it can be pickled."""
        from ppod_ros.algo.checkpoint import save_checkpoint

        gail = learner.reward_transform
        extra = {"gail": gail.state_dict()} if gail is not None else {}
        return save_checkpoint(self.checkpoint_path, learner, history, world, **extra)

    def load_checkpoint(self, learner: Learner, history: list) -> dict | None:
        """Restore the learner, GAIL's discriminator and ``history`` (in place) from
        ``run_dir/checkpoint.pt``; ``None`` if there is none. The RNGs are the caller's to restore
        (``set_rng_state(state["rng"])``) once everything else is rebuilt."""
        from ppod_ros.algo.checkpoint import load_checkpoint

        if not self.checkpoint_path.exists():
            return None
        state = load_checkpoint(self.checkpoint_path, learner)
        history[:] = list(state.get("history", []))
        if learner.reward_transform is not None and "gail" in state:
            learner.reward_transform.load_state_dict(state["gail"])
        return state

    def save_bc_model(self, learner: Learner) -> Path:
        """``run_dir/bc_model.pt``: the weights of a cloned policy (BC has no checkpoint to resume)."""
        import torch

        self.run_dir.mkdir(parents=True, exist_ok=True)
        state = {"model": learner.model.state_dict()}
        return atomic_write(self.bc_model_path, lambda f: torch.save(state, f))

    def load_policy(self, learner: Learner, weights: Path | None = None) -> dict:
        """Load a trained policy's weights into ``learner.model`` and return the file's state:
        ``weights``, or the run's ``checkpoint.pt`` (an online algorithm) or ``bc_model.pt`` (BC),
        the run's own algorithm's first. Policy snapshots load too. A missing or foreign file is a
        :class:`ConfigError` naming it, so ``ppod eval`` and the inference-only learner node say
        the same."""
        import torch

        if weights is None:
            # the run's own algorithm's file first: a BC run in a folder that once held an online run
            order = (self.checkpoint_path, self.bc_model_path)
            weights = next((p for p in (order if self.algo.online else order[::-1]) if p.is_file()), None)
            if weights is None:
                raise ConfigError(f"{self.run_dir}: no checkpoint.pt or bc_model.pt (nothing trained there yet?)")
        elif not weights.is_file():
            raise ConfigError(f"{weights}: no such file")
        try:
            state = torch.load(weights, weights_only=False)
        except Exception as exc:  # noqa: BLE001 - a truncated or foreign file: say which
            raise ConfigError(f"{weights}: cannot be read as a torch file ({exc.__class__.__name__})") from None
        if not isinstance(state, dict) or not ("learner" in state or "model" in state):
            raise ConfigError(f"{weights}: not a checkpoint, snapshot or BC model of ppod_ros")
        try:
            learner.model.load_state_dict(state["learner"]["model"] if "learner" in state else state["model"])
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise ConfigError(f"{weights}: its weights do not fit the run's model ({first})") from None
        state["path"] = weights
        return state

    def run_logger(
        self,
        save_checkpoint: Callable[[], Any] | None = None,
        log_updates: bool = False,
        on_snapshot: Callable[[Path, int], Any] | None = None,
    ) -> RunLogger:
        return RunLogger(self, save_checkpoint=save_checkpoint, log_updates=log_updates, on_snapshot=on_snapshot)

    # -- paths ---------------------------------------------------------------------------------
    @property
    def run_dir(self) -> Path:
        return Path(self.cfg.run_dir)

    @property
    def store_dir(self) -> Path:
        return self.run_dir / "replay"

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT_NAME

    @property
    def bc_model_path(self) -> Path:
        return self.run_dir / "bc_model.pt"


def build(cfg: Config, *, shares_machine: bool = False, log: Log = print, seed: bool = True) -> Experiment:
    """The experiment for ``cfg``: seeds Python's and numpy's RNGs (torch's, and its threads, when
    the first part that uses torch is made) and reads the env's spaces (one env made and closed).
    ``shares_machine``: this process runs beside other processes of the stack (a node)."""
    if seed:
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
    env = make_env(cfg)
    try:
        obs_space, action_space = env.observation_space, env.action_space
    finally:
        env.close()
    return Experiment(
        cfg,
        algorithm(cfg.algo),
        obs_space,
        action_space,
        log,
        shares_machine=shares_machine,
        seed_torch=seed,
    )


def preflight(cfg: Config, log: Log = print) -> None:
    """What a whole stack needs, checked before any node starts (the launcher): the env can be
    made, and the algorithm finds the demonstrations it needs, for this task and observation shape.
    Raises :class:`ConfigError` with one line naming the problem."""
    exp = build(cfg, seed=False, log=log)
    exp.store()
    if exp.algo.reward == "gail":
        exp.learner(1)


# ---------------------------------------------------------------------------------------------
# the run logger: one row per update into history, TensorBoard, checkpoints, the summary
# ---------------------------------------------------------------------------------------------
REPLAY_KEYS = (
    "live_episodes",
    "live_frames",
    "replayed_frames",
    "success_rate",
    "mean_return",
    "mean_length",
    "rho",
    "phi",
    "dr_size",
    "dv_size",
)


class RunLogger:
    """Side work after every update (SB3's callbacks, in one place): a history row of the learner's
    counters, the replay side's statistics and the losses; TensorBoard scalars in ``run_dir/tb``; a
    checkpoint every ``log.checkpoint_every`` updates; the policy's weights every
    ``log.snapshot_every`` frames in ``run_dir/snapshots/model_<frames>.pt`` (what the policy did
    at several points of training, for ``ppod eval --weights``); ``run_dir/summary.json`` at the end."""

    def __init__(
        self,
        exp: Experiment,
        save_checkpoint: Callable[[], Any] | None = None,
        log_updates: bool = False,
        on_snapshot: Callable[[Path, int], Any] | None = None,
    ):
        self.exp = exp
        self.on_snapshot = on_snapshot  # called (snapshots folder, frames) after each policy snapshot
        self.cfg = exp.cfg.log
        self.save_checkpoint = save_checkpoint
        self.log_updates = log_updates
        self.history: list[dict] = []
        self._demos = self._read_demos()  # for the critic's max V on them in every row
        self._demo_seqs: list | None = None  # them as the learner sees them (stacked at the first row)
        self.t0 = time.monotonic()
        # a resumed run's rows go on from the restored history's last time (set at the first row)
        self._time_base: float | None = None
        self._snapshot_at: int | None = None  # the next snapshot's frame count (set at the first update)
        exp.run_dir.mkdir(parents=True, exist_ok=True)
        self.writer = None
        if self.cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(exp.run_dir / "tb"))

    def record(self, learner: Learner, replay_stats: dict[str, Any]) -> dict[str, Any]:
        """Call from ``learner.on_update``; returns the row. ``time`` is the training's wall time
        in seconds, carried over the sittings of a resumed run (the restored history's last time
        plus this sitting's)."""
        if self._time_base is None:
            self._time_base = float(self.history[-1].get("time", 0.0)) if self.history else 0.0
        row: dict[str, Any] = {
            "update": learner.updates,
            "frames": learner.frames,
            "fps": learner.fps,
            "time": self._time_base + time.monotonic() - self.t0,
        }
        row.update({k: float(replay_stats[k]) for k in REPLAY_KEYS if k in replay_stats})
        demo_value = self._demo_value(learner)
        if demo_value is not None:
            row["demo_value_max"] = demo_value
        row.update({k: float(v) for k, v in learner.last_update_stats.items()})
        self.history.append(row)
        if self.writer is not None:
            for k, v in row.items():
                if k not in ("update", "frames") and v == v:  # skip NaN
                    self.writer.add_scalar(f"train/{k}", v, learner.frames)
        if self.log_updates:
            self.exp.log(
                f"update {learner.updates}: {learner.frames} frames, {learner.fps:.0f} fps"
                + (f", success {row['success_rate']:.2f}" if "success_rate" in row else "")
            )
        self._snapshot(learner)
        every = self.cfg.checkpoint_every
        if self.save_checkpoint is not None and every > 0 and learner.updates % every == 0:
            self.save_checkpoint()
        return row

    def _snapshot(self, learner: Learner) -> None:
        every = self.cfg.snapshot_every
        if every <= 0:
            return
        d = self.exp.run_dir / "snapshots"
        if self._snapshot_at is None:  # the first update; a resumed run goes on after its last snapshot
            kept = [int(f.stem.split("_")[1]) for f in d.glob("model_*.pt")] if d.is_dir() else []
            self._snapshot_at = max(kept) // every * every + every if kept else 0
        if learner.frames < self._snapshot_at:
            return
        import torch

        d.mkdir(exist_ok=True)
        snapshot = {"model": learner.model.state_dict(), "frames": learner.frames, "updates": learner.updates}
        atomic_write(d / f"model_{learner.frames:09d}.pt", lambda f: torch.save(snapshot, f))
        if self.on_snapshot is not None:
            self.on_snapshot(d, learner.frames)
        self._snapshot_at = learner.frames // every * every + every

    def _read_demos(self) -> list[Episode]:
        """The demonstrations of an algorithm that loads them into D_R (none for vanilla PPO)."""
        if not self.exp.algo.loads_demos:
            return []
        try:
            return self.exp.demos()
        except ConfigError as exc:  # a learner on a machine without the demo folder
            self.exp.log(f"max V on the demonstrations is not recorded: {exc}")
            return []

    def _demo_value(self, learner: Learner) -> float | None:
        """``max_t V(s_t)`` of the critic on the demonstrations (how much it expects along them),
        the same in every process that trains; ``None`` without demonstrations."""
        from ppod_ros.algo.bc import demo_sequences, max_value_on

        if not self._demos:
            return None
        if self._demo_seqs is None:
            self._demo_seqs = demo_sequences(self._demos, learner.k)
        return max_value_on(learner.model, self._demo_seqs)

    def write_summary(self, summary: dict[str, Any]) -> Path:
        summary = {**summary, "history": self.history}
        path = self.exp.run_dir / "summary.json"
        path.write_text(json.dumps(summary, indent=2, default=float))
        return path

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
