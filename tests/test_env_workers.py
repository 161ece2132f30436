"""Live env slots in worker processes (``env_processes``): the same run as in one process, errors
raised in the trainer, a dead worker reported."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from ppod_ros.algo.env_workers import EnvWorkerError, EnvWorkers
from ppod_ros.algo.sources import LiveSlot, StepError, live_seeds
from ppod_ros.core.config import load_config
from ppod_ros.core.protocol import ActionMsg
from ppod_ros.experiment import make_env
from ppod_ros.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
QUIET = ["log.progress=false", "log.tensorboard=false", "log.checkpoint_every=0"]
SMALL = ["num_envs=4", "ppo.num_steps=32", "ppo.num_minibatches=2", "ppo.epochs=2", "total_frames=512"]


def corridor(tmp_path, *over):
    return load_config(ROOT / "config" / "test_corridor.yaml", [f"run_dir={tmp_path}", *QUIET, *SMALL, *over])


def params(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def test_workers_step_the_same_episodes_as_the_slots_in_process():
    cfg = corridor("/tmp/unused")
    seeds = live_seeds(cfg, range(3))
    local = {k: LiveSlot(make_env(cfg), seed=s) for k, s in seeds.items()}
    with EnvWorkers(cfg, seeds, processes=2) as pool:
        assert pool.processes == 2
        expect = {}
        for k in seeds:
            pool.slots[k].submit_start(uid=100 + k)
            expect[k] = local[k].start(100 + k)
        rng = np.random.default_rng(0)
        episodes = 0
        for _ in range(60):
            remote = pool.collect()
            for k in seeds:
                assert remote[k].key == expect[k].key and remote[k].reward == expect[k].reward
                assert np.array_equal(remote[k].obs, expect[k].obs) and remote[k].done == expect[k].done
                assert pool.slots[k].done == expect[k].done
            for k in seeds:
                if expect[k].done:
                    episodes += 1
                    pool.slots[k].submit_start(uid=100 + k)
                    expect[k] = local[k].start(100 + k)
                else:
                    a = ActionMsg(*expect[k].key, action=np.array([float(rng.integers(0, 2))]))
                    pool.slots[k].submit_step(a)
                    expect[k] = local[k].step(a)
        assert episodes >= 3  # the comparison crossed episode ends


def test_training_with_env_processes_is_bit_identical_to_one_process(tmp_path):
    one = Trainer(corridor(tmp_path / "a"))
    one.run()
    two = Trainer(corridor(tmp_path / "b", "env_processes=2"))
    try:
        two.run()
    finally:
        two.close()
    assert two.learner.updates == one.learner.updates == 4
    assert torch.equal(params(two.learner.model), params(one.learner.model))
    assert two.coord.stats()["live_episodes"] == one.coord.stats()["live_episodes"]
    assert [r["policy_loss"] for r in two.history] == [r["policy_loss"] for r in one.history]


def test_a_bad_action_is_raised_in_the_trainer_and_a_dead_worker_is_reported():
    cfg = corridor("/tmp/unused")
    with EnvWorkers(cfg, live_seeds(cfg, range(2)), processes=2) as pool:
        pool.slots[0].submit_start(uid=7)
        pool.slots[1].submit_start(uid=8)
        first = pool.collect()
        pool.slots[0].submit_step(ActionMsg(7, 5, action=np.array([0.0])))  # not the pending step
        pool.slots[1].submit_step(ActionMsg(*first[1].key, action=np.array([0.0])))
        with pytest.raises(StepError, match="pending step is"):
            pool.collect()
        os.kill(pool._procs[1].pid, signal.SIGKILL)
        pool._procs[1].join()
        pool.slots[1].submit_step(ActionMsg(8, 1, action=np.array([0.0])))
        with pytest.raises(EnvWorkerError, match="died"):
            pool.collect()


def test_a_worker_that_cannot_build_its_env_is_a_clear_error():
    cfg = corridor("/tmp/unused", "env_id=ppod_ros/NoSuchTask-v0")
    with pytest.raises(EnvWorkerError, match="could not build its envs.*NoSuchTask"):
        EnvWorkers(cfg, live_seeds(cfg, range(2)), processes=1)


def test_reseed_gives_the_running_workers_new_start_positions_without_new_processes():
    """A resumed sitting's new seeds reach the slots in the workers already running (the same envs
    and processes); each slot's next episode starts where a fresh slot with that seed starts."""
    cfg = load_config(ROOT / "config" / "sparse_lunar_lander.yaml", [*QUIET, "num_envs=2"])
    first, later = live_seeds(cfg, range(2)), live_seeds(cfg, range(2), sitting=3)
    with EnvWorkers(cfg, first, processes=2) as pool:
        pids = [p.pid for p in pool._procs]
        for k in first:
            pool.slots[k].submit_start(uid=k)
        before = pool.collect()
        pool.reseed(later)
        assert [p.pid for p in pool._procs] == pids and all(s.done for s in pool.slots.values())
        for k in later:
            pool.slots[k].submit_start(uid=10 + k)
        after = pool.collect()
    for k in later:
        expect = LiveSlot(make_env(cfg), seed=later[k]).start(10 + k)
        assert np.array_equal(after[k].obs, expect.obs) and after[k].key == (10 + k, 0)
        assert not np.array_equal(after[k].obs, before[k].obs)  # not the first sitting's start


def test_a_resumed_sitting_reseeds_the_workers_it_started_instead_of_starting_them_again(tmp_path):
    first = Trainer(corridor(tmp_path, "env_processes=1", "log.checkpoint_every=1"))
    try:
        first.run()
    finally:
        first.close()
    resumed = Trainer(corridor(tmp_path, "env_processes=1", "total_frames=640"))
    try:
        pids = [p.pid for p in resumed.pool._procs]
        resumed.load_checkpoint()
        assert [p.pid for p in resumed.pool._procs] == pids and all(p.is_alive() for p in resumed.pool._procs)
        resumed.run()
        assert resumed.learner.updates == 5
    finally:
        resumed.close()
