"""In-process trainer: the same core objects the ROS nodes wrap, wired together with no DDS.

``ppod train CONFIG [--set group.key=value ...] [--resume]`` reads the same ``ros__parameters``
file the nodes load, and builds its parts with the same factory (:func:`ppod_ros.experiment.build`).
The loop is the step protocol itself: the learner answers steps, each answer goes to the slot's
current source (a live env or a replayed episode), and the coordinator records live episodes and
decides each new episode's source.

Checkpoints (``run_dir/checkpoint.pt``, every ``log.checkpoint_every`` updates and at the end) hold
the model, optimiser, counters, every RNG and, when the envs can be pickled, the whole running state
(envs, sources, coordinator, in-flight steps), so ``--resume`` continues bit-identically. Envs whose
running state cannot be pickled (Box2D's EzPickle makes a fresh env; PyBullet refuses) restart
their episodes on resume, with the replay store reloaded from ``run_dir/replay`` and the schedule's
RNG and live-play record from the store's ``extra`` (:meth:`~ppod_ros.algo.sources.Coordinator.persist`).
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path
from typing import Any

from gymnasium.utils import EzPickle

from ppod_ros.algo.checkpoint import set_rng_state
from ppod_ros.algo.learner import Learner
from ppod_ros.algo.replay.persistence import save_store
from ppod_ros.algo.sources import LiveSlot, ReplaySlot, live_seeds
from ppod_ros.core.config import (
    Config,
    ConfigError,
    add_override_arguments,
    load_config,
    overrides_from_args,
    write_params_file,
)
from ppod_ros.experiment import Experiment, build, claim_run_dir


class Trainer:
    def __init__(self, cfg: Config, log=print):
        self.cfg = cfg
        self.log = log
        self.exp: Experiment = build(cfg, log=log)
        write_params_file(cfg, self.exp.run_dir / "config.yaml", "written by `ppod train`: this run's configuration")
        self.n = cfg.num_envs
        self.pool: Any = None  # EnvWorkers when env_processes > 0: the live slots step in worker processes
        self.envs: list = []
        self.lives: list = []
        self._live_slots(live_seeds(cfg, range(self.n)))  # the same seeds as sim_node's slots
        self.store = self.exp.store()
        self.coord = self.exp.coordinator(self.store, self.n)
        self.learner = self.exp.learner(self.n, logger=log)
        self.learner.on_update = self._on_update
        self.sources: list = [None] * self.n
        self.msgs: dict = {}
        # A checkpoint is due after an update, but it is written at the top of the next loop turn:
        # inside the update the learner has answered steps the loop has not passed on yet, and a
        # world pickled there would resume with steps the learner already answered.
        self._checkpoint_due = False
        self.logger = self.exp.run_logger(save_checkpoint=self._request_checkpoint, on_snapshot=self._snapshot_store)
        self._progress = None

    def _live_slots(self, seeds: dict[int, int]) -> None:
        """The live slots, seeded with ``seeds`` (slot -> env seed), in worker processes with
        ``env_processes`` (running ones keep their envs and take the new seeds) or here."""
        if self.cfg.env_processes > 0:
            from ppod_ros.algo.env_workers import EnvWorkers

            if self.pool is not None:
                self.pool.reseed(seeds)
            else:
                self.pool = EnvWorkers(self.cfg, seeds, self.cfg.env_processes)
            self.lives = [self.pool.slots[i] for i in range(self.n)]
        else:
            self.envs = self.envs or [self.exp.env() for _ in range(self.n)]
            self.lives = [LiveSlot(env, seed=seeds[i]) for i, env in enumerate(self.envs)]

    # -- episodes ---------------------------------------------------------------------------
    def _start(self, slot: int, msgs: dict) -> None:
        """Start the slot's next episode from the source the coordinator picks; its first step goes
        into ``msgs`` (a slot in a worker process sends it with the others, in :meth:`_collect`)."""
        d = self.coord.next_source(slot)
        if d.kind == "live":
            src = self.lives[slot]
        else:
            assert d.episode is not None, "a replay decision carries its episode"
            src = ReplaySlot(d.episode)
        self.sources[slot] = src
        if getattr(src, "remote", False):
            src.submit_start()
            return
        msg = src.start()
        self.coord.observe_step(slot, msg)
        msgs[slot] = msg

    def _collect(self, msgs: dict) -> dict:
        """The steps of the slots in worker processes join ``msgs``, in slot order (the learner
        batches them in that order, so the run does not depend on where the envs step)."""
        if self.pool is not None:
            for slot, m in self.pool.collect().items():
                self.coord.observe_step(slot, m)
                msgs[slot] = m
        return dict(sorted(msgs.items()))

    def _route(self, actions: dict) -> dict:
        """Pass each action to its slot's source; the steps that come back at once (replays, envs
        in this process) are returned, the others are sent to the worker processes."""
        msgs: dict = {}
        for slot, a in actions.items():
            self.coord.observe_action(slot, a)
            src = self.sources[slot]
            if src.done:
                self.coord.episode_finished(slot)
                self._start(slot, msgs)
            elif getattr(src, "remote", False):
                src.submit_step(a)
            else:
                m = src.step(a)
                self.coord.observe_step(slot, m)
                msgs[slot] = m
        return msgs

    def _turn(self) -> None:
        """Lockstep: answer every pending step, then step every slot."""
        actions = self.learner.act(self.msgs)
        if not actions:  # in process every step is answered, held ones by the update
            raise RuntimeError(
                f"the learner answered none of the {len(self.msgs)} pending steps "
                f"(rejected: {self.learner.rejected}); the run cannot go on"
            )
        self.msgs = self._collect(self._route(actions))

    # -- loop -------------------------------------------------------------------------------
    def run(self) -> dict:
        if not self.msgs:
            msgs: dict = {}
            for s in range(self.n):
                self._start(s, msgs)
            self.msgs = self._collect(msgs)
        t0 = time.perf_counter()
        self._open_progress()
        try:
            while not self.learner.done:
                if self._checkpoint_due:
                    self._checkpoint_due = False
                    self.save_checkpoint()
                self._turn()
        finally:
            self._close_progress()
        self.save_checkpoint()
        summary = self.summary()
        summary["wall_s"] = time.perf_counter() - t0
        self.logger.write_summary(summary)
        self.logger.close()
        summary["history"] = self.logger.history
        return summary

    def summary(self) -> dict:
        s = self.coord.stats()
        s.update(self.learner.stats())
        return s

    @property
    def history(self) -> list[dict]:
        return self.logger.history

    def _on_update(self, learner: Learner) -> None:
        row = self.logger.record(learner, self.coord.stats())
        if self._progress is not None:
            self._progress.update(self._task, completed=learner.frames, stats=self._stats_text(row))

    @staticmethod
    def _stats_text(row: dict) -> str:
        return (
            f"{row['fps']:7.0f} fps  return {row['mean_return']:8.3f}  success {row['success_rate']:5.2f}"
            f"  rho {row['rho']:.3f} phi {row['phi']:.3f}  |D_R| {row['dr_size']:.0f} |D_V| {row['dv_size']:.0f}"
        )

    def _open_progress(self):
        if not self.cfg.log.progress:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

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
            f"{self.cfg.algo} {self.cfg.task}", total=self.learner.total_frames, completed=self.learner.frames, stats=""
        )

    def _close_progress(self):
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def close(self) -> None:
        """Stop the env worker processes, if any."""
        if self.pool is not None:
            self.pool.close()

    # -- checkpoints ------------------------------------------------------------------------
    def _snapshot_store(self, folder: Path, frames: int) -> None:
        """D_R and D_V as they stand at a policy snapshot, in ``folder/replay_<frames>`` for
        ``ppod buffers``; bags the run's own store has written are hard-linked, not copied. Not
        read by ``--resume``, which takes the store saved with the checkpoint."""
        if len(self.store):
            save_store(self.store, folder / f"replay_{frames:09d}", link_from=self.exp.store_dir)

    def _request_checkpoint(self) -> None:
        self._checkpoint_due = True

    def save_checkpoint(self) -> Path:
        """The learner, the store and (when picklable) the running world, at a point where the
        pending steps ``msgs`` are exactly the ones the learner expects next."""
        self.coord.persist()  # the schedule's RNG and the success window, for a restart without the world
        self.store.save(self.exp.store_dir)
        world = None
        # EzPickle envs (Box2D) pickle as a fresh env, not as the running one: no world for them;
        # nor for envs in worker processes.
        if self.pool is None and not any(isinstance(env.unwrapped, EzPickle) for env in self.envs):
            try:
                world = pickle.dumps((self.envs, self.lives, self.sources, self.coord, self.msgs))
            except Exception:  # noqa: BLE001 - envs with C handles (PyBullet) cannot be pickled
                world = None
        return self.exp.save_checkpoint(self.learner, self.logger.history, world)

    def load_checkpoint(self) -> None:
        state = self.exp.load_checkpoint(self.learner, self.logger.history)
        if state is None:
            raise ConfigError(f"--resume: no checkpoint at {self.exp.checkpoint_path}")
        world = None
        if state["world"] is not None:
            try:
                world = pickle.loads(state["world"])
            except TypeError as exc:  # an env that cannot be restored (PyBullet): restart the episodes
                self.log(f"--resume: the running world cannot be restored ({exc}); episodes restart")
        if world is not None:
            self.envs, self.lives, self.sources, self.coord, self.msgs = world
            self.store = self.coord.store
        else:
            self.store = self.exp.store(resume=True)
            # the store's saved schedule RNG wins; the seed serves stores saved before it was kept
            self.coord = self.exp.coordinator(self.store, self.n, seed=self.cfg.seed + self.learner.updates)
            self.learner.drop_in_flight()  # episodes restart
            self.msgs = {}
            # ... from new start positions: the slots' first seeds would replay the first sitting's
            self._live_slots(live_seeds(self.cfg, range(self.n), sitting=self.learner.updates))
        set_rng_state(state["rng"])


def train_bc(cfg: Config, log=print) -> dict:
    """Behaviour cloning on the demonstrations only, then an evaluation on the live env."""
    from ppod_ros.algo.bc import evaluate_policy

    exp = build(cfg, log=log)
    write_params_file(cfg, exp.run_dir / "config.yaml", "written by `ppod train`: this run's configuration")
    t0 = time.perf_counter()
    learner, losses, n_demos = exp.cloned_policy()
    res = evaluate_policy(
        learner, exp.env(), cfg.bc.eval_episodes, seed=10_000 + cfg.seed, success_threshold=cfg.replay.success_threshold
    )
    res.update(
        demos=n_demos, final_bc_loss=losses[-1] if losses else float("nan"), wall_s=time.perf_counter() - t0, frames=0
    )
    exp.save_bc_model(learner)
    (exp.run_dir / "summary.json").write_text(json.dumps(res, indent=2))
    log(f"BC on {n_demos} demos: success {res['success_rate']:.2f}, return {res['mean_return']:.3f}")
    return res


def train(cfg: Config, resume: bool = False, log=print) -> dict:
    from ppod_ros.core.registry import algorithm

    if not algorithm(cfg.algo).online:
        return train_bc(cfg, log=log)
    trainer = Trainer(cfg, log=log)
    try:
        if resume:
            trainer.load_checkpoint()
        return trainer.run()
    finally:
        trainer.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="ppod train", description="Train in one process (no ROS) from a ros__parameters config file."
    )
    ap.add_argument("config", help="config/*.yaml (the same file the ROS nodes load)")
    add_override_arguments(ap)
    again = ap.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from run_dir/checkpoint.pt")
    again.add_argument(
        "--overwrite", action="store_true", help="replace the run run_dir holds (else a run_dir with a run is refused)"
    )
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
        removed = claim_run_dir(cfg.run_dir, resume=args.resume, overwrite=args.overwrite)
        if removed:
            print(f"ppod train: --overwrite: removed {', '.join(removed)} from {cfg.run_dir}", file=sys.stderr)
        summary = train(cfg, resume=args.resume)
    except ConfigError as exc:
        print(f"ppod train: {exc}", file=sys.stderr)
        return 2
    keys = (
        "frames",
        "updates",
        "success_rate",
        "mean_return",
        "live_episodes",
        "rho",
        "phi",
        "dr_size",
        "dv_size",
        "wall_s",
    )
    print(json.dumps({k: summary.get(k) for k in keys}, indent=2, default=float))
    return 0
