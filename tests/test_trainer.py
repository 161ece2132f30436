"""In-process trainer: checkpoints/resume, and learning mechanics on small problems.

The learning checks are seeded and sized so that their outcome is certain with margin on these
2-core machines (each well under three minutes).
"""

import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ppod_ros.core.config import load_config
from ppod_ros.trainer import Trainer
from ppod_ros.trainer import main as train_main

ROOT = Path(__file__).resolve().parents[1]
QUIET = ["log.progress=false", "log.tensorboard=false"]


def cfg_for(name, tmp_path, *over):
    return load_config(ROOT / "config" / name, [f"run_dir={tmp_path}", *QUIET, *over])


def params(model):
    return torch.cat([p.detach().flatten() for p in model.parameters()])


@pytest.mark.parametrize("algo", ["ppo", "ppod"])
def test_resume_is_bit_identical(tmp_path, algo):
    n, T = 4, 32
    base = [
        "ppo.num_steps=32",
        "ppo.num_minibatches=2",
        "ppo.epochs=2",
        f"num_envs={n}",
        f"algo={algo}",
        "log.checkpoint_every=0",
    ]
    # uninterrupted: 4 updates
    full = Trainer(cfg_for("test_corridor.yaml", tmp_path / "a", *base, f"total_frames={4 * n * T}"))
    full.run()
    # interrupted after 3 updates, resumed in a fresh Trainer for the 4th
    part = Trainer(cfg_for("test_corridor.yaml", tmp_path / "b", *base, f"total_frames={3 * n * T}"))
    part.run()
    assert part.learner.updates == 3
    resumed = Trainer(cfg_for("test_corridor.yaml", tmp_path / "b", *base, f"total_frames={4 * n * T}"))
    resumed.load_checkpoint()
    resumed.run()
    assert resumed.learner.updates == full.learner.updates == 4
    assert torch.equal(params(resumed.learner.model), params(full.learner.model))
    assert resumed.coord.stats()["live_episodes"] == full.coord.stats()["live_episodes"]
    # and the optimiser state matches too
    s1, s2 = full.learner.ppo.optimizer.state_dict()["state"], resumed.learner.ppo.optimizer.state_dict()["state"]
    assert all(torch.equal(s1[k]["exp_avg"], s2[k]["exp_avg"]) for k in s1)


@pytest.mark.parametrize("algo", ["ppo", "ppod"])
def test_resume_from_a_mid_run_checkpoint_is_bit_identical(tmp_path, algo):
    """The run is 'killed' right after a checkpoint chosen at random (its files copied away, as a
    kill -9 would leave them), resumed from that copy, and ends exactly where the uninterrupted run
    ends."""
    n, T, updates = 4, 32, 5
    base = [
        f"ppo.num_steps={T}",
        "ppo.num_minibatches=2",
        "ppo.epochs=2",
        f"num_envs={n}",
        f"algo={algo}",
        "log.checkpoint_every=1",
        f"total_frames={updates * n * T}",
    ]
    kill_after = random.Random().randint(1, updates - 1)  # which checkpoint survives the "kill"
    full = Trainer(cfg_for("test_corridor.yaml", tmp_path / "a", *base))
    save, saved = full.save_checkpoint, []

    def save_and_copy():
        path = save()
        saved.append(full.learner.updates)
        if len(saved) == kill_after:
            shutil.copytree(tmp_path / "a", tmp_path / "b")
        return path

    full.save_checkpoint = save_and_copy
    full.run()
    assert full.learner.updates == updates and (tmp_path / "b").exists(), (kill_after, saved)
    resumed = Trainer(cfg_for("test_corridor.yaml", tmp_path / "b", *base))
    resumed.load_checkpoint()
    assert resumed.learner.updates == saved[kill_after - 1] < updates
    resumed.run()
    assert resumed.learner.updates == updates, f"killed after checkpoint {kill_after}"
    assert torch.equal(params(resumed.learner.model), params(full.learner.model)), f"killed after {kill_after}"
    assert resumed.coord.stats()["live_episodes"] == full.coord.stats()["live_episodes"]


def test_kill_9_at_a_random_point_then_resume_finishes_bit_identically(tmp_path):
    """`ppod train` as a process, kill -9 at a random moment after its second checkpoint, then
    `--resume`: it finishes (no hang) with the same model as an uninterrupted run."""
    args = [
        str(ROOT / "config" / "test_corridor.yaml"),
        "--no-progress",
        "--set",
        "log.tensorboard=false",
        "--set",
        "log.checkpoint_every=2",
        "--set",
        "ppo.num_steps=32",
        "--set",
        "num_envs=4",
        "--frames",
        str(300 * 4 * 32),
    ]
    cmd = [sys.executable, "-m", "ppod_ros.tools.cli", "train", *args]
    assert subprocess.run([*cmd, "--run-dir", str(tmp_path / "full")], capture_output=True, timeout=300).returncode == 0
    proc = subprocess.Popen(
        [*cmd, "--run-dir", str(tmp_path / "run")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    ck = tmp_path / "run" / "checkpoint.pt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if torch.load(ck, weights_only=False)["learner"]["updates"] >= 2:
                break
        except (FileNotFoundError, EOFError, RuntimeError):
            pass
        time.sleep(0.05)
    time.sleep(random.uniform(0.0, 1.0))  # somewhere in the run: mid-rollout, mid-update or mid-save
    assert proc.poll() is None, "the run ended before the kill: make it longer"
    proc.kill()
    proc.wait()
    r = subprocess.run(
        [*cmd, "--run-dir", str(tmp_path / "run"), "--resume"], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)["learner"]
    b = torch.load(ck, weights_only=False)["learner"]
    assert b["updates"] == a["updates"] == 300
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, capsys):
    rc = train_main(
        [str(ROOT / "config" / "test_corridor.yaml"), "--resume", "--run-dir", str(tmp_path / "none"), "--no-progress"]
    )
    assert rc == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_checkpoints_written_every_n_updates(tmp_path):
    cfg = cfg_for(
        "test_corridor.yaml",
        tmp_path,
        "ppo.num_steps=16",
        "num_envs=2",
        "total_frames=96",
        "log.checkpoint_every=1",
        "log.tensorboard=true",
    )
    Trainer(cfg).run()
    assert (tmp_path / "checkpoint.pt").exists()
    assert (tmp_path / "replay" / "index.json").exists()
    assert any((tmp_path / "tb").iterdir())
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert ck["learner"]["updates"] == 3


@pytest.mark.slow
def test_vanilla_ppo_solves_cartpole(tmp_path):
    tr = Trainer(cfg_for("cartpole.yaml", tmp_path))
    s = tr.run()
    # CartPole-v1 is solved at a mean return of 475; a random policy scores about 22.
    last = [h["mean_return"] for h in s["history"][-5:]]
    assert min(last) > 300, last


@pytest.mark.slow
def test_ppod_solves_corridor_where_vanilla_ppo_never_succeeds(tmp_path):
    ppod = Trainer(cfg_for("test_corridor.yaml", tmp_path / "ppod", "algo=ppod")).run()
    ppo = Trainer(cfg_for("test_corridor.yaml", tmp_path / "ppo", "algo=ppo")).run()
    # PPO+D: one demonstration is enough to solve it (measured: 1.0 from about 20k frames on).
    assert ppod["success_rate"] >= 0.9, ppod["history"][-1]
    assert ppod["dr_size"] > 1  # its own successes entered D_R
    assert ppod["rho"] == pytest.approx(0.1)  # phi = 0: Eq. 5 moves nothing
    # Vanilla PPO with the same budget: a random policy succeeds with probability ~1.5e-6 per episode.
    assert max(h["success_rate"] for h in ppo["history"] if h["success_rate"] == h["success_rate"]) == 0.0
    assert ppo["episodes_dr"] == 0 and ppo["episodes_dv"] == 0


def test_every_update_records_the_critics_max_value_on_the_demonstrations(tmp_path):
    """``demo_value_max`` in each history row is max_t V(s_t) of the critic right after that
    update on the demonstrations, a recurrent state reset at their start (RunLogger: the same for the
    learner node); vanilla PPO, which loads no demonstrations, has none."""
    from ppod_ros.algo.bc import demo_sequences, max_value_on

    small = ["ppo.num_steps=16", "num_envs=2", "total_frames=96"]
    trainer = Trainer(cfg_for("test_corridor.yaml", tmp_path / "demos", "algo=ppod", *small))
    seen = []
    record = trainer.logger.record

    def spy(learner, stats):  # the value the row must hold, computed independently after the update
        seen.append(max_value_on(learner.model, demo_sequences(trainer.exp.demos(), learner.k)))
        return record(learner, stats)

    trainer.logger.record = spy
    history = trainer.run()["history"]
    assert len(history) == 3 and [h["demo_value_max"] for h in history] == pytest.approx(seen, abs=1e-6)
    assert len(set(seen)) == 3  # each update moved the critic
    plain = Trainer(cfg_for("test_corridor.yaml", tmp_path / "ppo", "algo=ppo", *small)).run()  # demo_dir set
    assert all("demo_value_max" not in h for h in plain["history"])


@pytest.mark.slow
def test_gru_policy_solves_memory_task_feedforward_cannot(tmp_path):
    common = [
        "env_id=ppod_ros/MemoryCue-v0",
        "num_envs=8",
        "ppo.num_steps=40",
        "ppo.num_minibatches=2",
        "ppo.epochs=4",
        "ppo.lr=0.001",
        "ppo.entropy_coef=0.01",
        "ppo.gamma=0.99",
        "total_frames=40000",
        "algo=ppo",
        "log.window=200",
    ]
    gru = Trainer(
        cfg_for("cartpole.yaml", tmp_path / "gru", *common, "model.kind=cnn_gru", "model.gru_hidden=64")
    ).run()
    # The feed-forward baseline sees the same image stream through an MLP (no memory).
    ff = Trainer(
        cfg_for("cartpole.yaml", tmp_path / "ff", *common, "env_id=ppod_ros/MemoryCueVector-v0", "model.kind=mlp")
    ).run()
    assert gru["success_rate"] >= 0.9, gru["history"][-1]
    assert 0.3 <= ff["success_rate"] <= 0.7  # a memoryless policy can only guess


def test_gail_reward_is_what_ppo_optimises(tmp_path):
    """The discriminator's reward replaces the env reward before GAE (the authors' code lost it)."""
    cfg = cfg_for(
        "test_corridor.yaml",
        tmp_path,
        "algo=gail",
        "ppo.num_steps=32",
        "num_envs=2",
        "total_frames=64",
        "log.checkpoint_every=0",
    )
    tr = Trainer(cfg)
    seen = {}
    orig = tr.learner.storage.compute_returns

    def spy(last_values, gamma, lam):
        st = tr.learner.storage
        seen["rewards"] = st.rewards.copy()
        disc = tr.learner.reward_transform.disc
        obs, act = st.obs.reshape(-1, *st.obs_shape), st.actions.reshape(-1, st.action_dim)
        seen["disc"] = disc.reward(obs, act).numpy().reshape(st.rewards.shape)
        orig(last_values, gamma, lam)

    tr.learner.storage.compute_returns = spy
    tr.run()
    r = seen["rewards"]
    # corridor env rewards are 0 except at the goal; the GAIL reward is the discriminator's and varies
    np.testing.assert_allclose(r, seen["disc"], rtol=1e-5, atol=1e-6)
    assert r.std() > 0 and np.count_nonzero(r) == r.size
    assert np.isfinite(tr.learner.reward_transform.last_loss)
    # the trained policy acts without the discriminator: evaluated with its demonstrations gone
    from ppod_ros.tools.cli import main as cli

    assert cli(["eval", str(tmp_path), "--episodes", "1", "--set", f"demo_dir={tmp_path / 'gone'}"]) == 0


def test_bc_baseline_learns_from_the_demo(tmp_path):
    from ppod_ros.trainer import train

    cfg = cfg_for("test_corridor.yaml", tmp_path, "algo=bc", "bc.epochs=300", "bc.eval_episodes=20")
    res = train(cfg, log=lambda *_: None)
    assert res["demos"] == 1 and res["success_rate"] >= 0.9


@pytest.mark.parametrize("anneal", [False, True])
def test_the_learning_rate_is_fixed_or_decays_linearly_over_the_frame_budget(tmp_path, anneal):
    small = ["num_envs=4", "ppo.num_steps=32", "total_frames=512", "ppo.lr=0.001", f"ppo.anneal_lr={anneal}"]
    t = Trainer(cfg_for("test_corridor.yaml", tmp_path, *small))
    t.run()
    lrs = [r["lr"] for r in t.history]
    # 128 frames an update: 0, 128, 256 and 384 of the 512 trained on before each
    assert lrs == pytest.approx([0.001, 0.00075, 0.0005, 0.00025] if anneal else [0.001] * 4, rel=1e-9, abs=0)
    assert t.learner.stats()["lr"] == lrs[-1] and "loss/lr" not in t.learner.stats()
    t.save_checkpoint()
    # a resume trains at the config's rate, not at the one the saved optimizer had
    resumed = Trainer(cfg_for("test_corridor.yaml", tmp_path, *small[:-1], "total_frames=640", "ppo.lr=0.002"))
    resumed.load_checkpoint()
    resumed.run()
    assert resumed.history[-1]["lr"] == pytest.approx(0.002, rel=1e-9, abs=0)


def test_evaluation_counts_how_the_episodes_ended(tmp_path):
    """success / failed (the task ended it) / time_limit (truncated), one of each by the seed."""
    import gymnasium as gym

    from ppod_ros.algo.bc import evaluate_policy
    from ppod_ros.experiment import build

    class ByTheSeed(gym.Wrapper):
        def reset(self, *, seed=None, options=None):
            self.kind = seed % 3
            return self.env.reset(seed=seed, options=options)

        def step(self, action):
            obs, _, _, _, info = self.env.step(action)
            return obs, float(self.kind == 0), self.kind < 2, self.kind == 2, info

    exp = build(cfg_for("test_corridor.yaml", tmp_path), log=lambda *_: None)
    res = evaluate_policy(exp.learner(1), ByTheSeed(exp.env()), episodes=7, seed=0)
    assert res["endings"] == {"success": 3, "failed": 2, "time_limit": 2}
    assert res["successes"] == [True, False, False] * 2 + [True] and sum(res["endings"].values()) == 7


def test_ppod_eval_runs_a_trained_policy_on_unseen_seeds(tmp_path, capsys):
    from ppod_ros.tools.cli import main as cli

    cfg = cfg_for("test_corridor.yaml", tmp_path, "ppo.num_steps=32", "num_envs=4", "total_frames=256")
    Trainer(cfg).run()
    assert (tmp_path / "config.yaml").exists()  # the run records its configuration
    assert cli(["eval", str(tmp_path), "--episodes", "3", "--seed", "500"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    assert res["episodes"] == 3 and 0.0 <= res["success_rate"] <= 1.0 and res["trained_frames"] == 256
    assert res["mean_length"] > 0 and Path(res["weights"]).name == "checkpoint.pt"
    assert len(res["successes"]) == 3 and np.mean(res["successes"]) == res["success_rate"]
    assert res["deterministic"] is True  # the mode by default, and with --deterministic
    assert "seeds_trained_on" not in res and "warning" not in capsys.readouterr().err
    # seeds a training slot began with are not unseen: said, and listed
    first = cfg.seed * 1000
    assert (
        cli(["eval", str(tmp_path), "--episodes", "2", "--seed", str(first + 3), "--out", str(tmp_path / "a/b.json")])
        == 0
    )
    out, err = capsys.readouterr()
    assert json.loads(out)["seeds_trained_on"] == [first + 3] and "not unseen" in err
    assert json.loads((tmp_path / "a" / "b.json").read_text())["seeds_trained_on"] == [first + 3]  # --out's folder made
    for flag, deterministic in (("--deterministic", True), ("--stochastic", False)):
        assert cli(["eval", str(tmp_path), "--episodes", "2", flag]) == 0
        assert json.loads(capsys.readouterr().out)["deterministic"] is deterministic
    with pytest.raises(SystemExit):  # one or the other
        cli(["eval", str(tmp_path), "--deterministic", "--stochastic"])
    assert "not allowed with argument" in capsys.readouterr().err
    assert cli(["eval", str(tmp_path / "nothing")]) == 2
    assert "no config.yaml" in capsys.readouterr().err
    # pictures need a camera task / an arena: a clear error, nothing written
    assert cli(["eval", str(tmp_path), "--episodes", "1", "--video", str(tmp_path / "v.gif")]) == 2
    assert "--video needs a camera task" in capsys.readouterr().err and not (tmp_path / "v.gif").exists()
    assert cli(["eval", str(tmp_path), "--episodes", "1", "--trajectory", str(tmp_path / "t.png")]) == 2
    assert "--trajectory needs an arena task" in capsys.readouterr().err
    assert cli(["eval", str(tmp_path), "--weights", str(tmp_path / "missing.pt")]) == 2
    assert f"--weights {tmp_path / 'missing.pt'}: no such file" in capsys.readouterr().err
    # a run folder that was moved or copied is evaluated from where it is, not where it was trained
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path, moved, ignore=shutil.ignore_patterns("moved"))
    (tmp_path / "checkpoint.pt").unlink()
    assert cli(["eval", str(moved), "--episodes", "1"]) == 0
    assert json.loads(capsys.readouterr().out)["weights"] == str(moved / "checkpoint.pt")


def test_snapshots_and_ppod_eval_pictures_on_an_arena(tmp_path, capsys):
    """log.snapshot_every keeps the policy at points of training; ppod eval evaluates one of them
    and saves the first episode (GIF, PNG strip) and the paths of the episodes on the floor plan."""
    import json

    from PIL import Image

    from ppod_ros.tools.cli import main as cli

    small = ["num_envs=2", "ppo.num_steps=16", "ppo.num_minibatches=1", "ppo.epochs=1", "model.gru_hidden=16"]
    cfg = cfg_for("one_box_easy_mini.yaml", tmp_path, *small, "total_frames=96", "log.snapshot_every=64")
    Trainer(cfg).run()
    snaps = sorted((tmp_path / "snapshots").glob("model_*.pt"))
    # updates at 32, 64, 96 frames: a snapshot at the first update, then at each multiple of 64 crossed
    assert [int(p.stem.split("_")[1]) for p in snaps] == [32, 64]
    assert torch.load(snaps[1])["frames"] == 64
    gif, strip, paths = tmp_path / "ep.gif", tmp_path / "ep.png", tmp_path / "paths.png"
    over = ["--set", "env_kwargs.time_limit=40"]
    args = ["eval", str(tmp_path), "--episodes", "3", "--weights", str(snaps[0]), *over]
    assert cli([*args, "--video", str(gif), "--trajectory", str(paths), "--trajectory-episodes", "2"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["trained_frames"] == 32 and res["episodes"] == 3 and res["weights"] == str(snaps[0])
    # one_box_easy's one box starts at the same place every episode: one layout, every episode in it
    assert len(res["box_starts"]) == 3 and len({str(b) for b in res["box_starts"]}) == 1
    (layout,) = res["success_by_boxes"].values()
    assert layout == {"episodes": 3, "successes": sum(res["successes"])}
    with Image.open(gif) as im:  # the first episode's observations (<= 20 steps), upscaled 4x
        assert 2 <= im.n_frames <= 21 and im.size == (64 * 4, 64 * 4)
    with Image.open(paths) as im:
        assert im.size[0] > 300 and im.size[1] > 300
    assert cli(["eval", str(tmp_path), "--episodes", "1", *over, "--video", str(strip)]) == 0
    with Image.open(strip) as im:  # up to 10 frames of 256 px, 4 px apart
        assert im.size[1] == 256 and (im.size[0] + 4) % 260 == 0 and im.size[0] > 256


def test_each_policy_snapshot_keeps_the_buffers_beside_it(tmp_path, capsys):
    """At each policy snapshot the in-process trainer keeps D_R and D_V as they stand, for
    ``ppod buffers``; bags the live store had written already are hard-linked, not copied."""
    from ppod_ros.algo.replay.persistence import load_store
    from ppod_ros.tools.cli import main as cli

    base = ["ppo.num_steps=32", "ppo.num_minibatches=2", "ppo.epochs=1", "num_envs=4", "algo=ppod"]
    base += ["replay.phi=0.3", "total_frames=512", "log.snapshot_every=256", "log.checkpoint_every=1"]
    trainer = Trainer(cfg_for("test_corridor.yaml", tmp_path, *base))
    seen: dict[int, tuple[list[int], list[int]]] = {}
    logger_snapshot = trainer.logger.on_snapshot

    def spy(folder, frames):  # what the store held when the snapshot was taken
        seen[frames] = (trainer.store.dr_ids(), trainer.store.dv_ids())
        logger_snapshot(folder, frames)

    trainer.logger.on_snapshot = spy
    trainer.run()
    snaps = tmp_path / "snapshots"
    assert sorted(int(p.stem.split("_")[1]) for p in snaps.glob("model_*.pt")) == sorted(seen) == [128, 256, 512]
    for frames, (dr, dv) in seen.items():
        kept = load_store(snaps / f"replay_{frames:09d}", strict=True)
        assert (kept.dr_ids(), kept.dv_ids()) == (dr, dv) and kept.demos()
    # the demonstration's bag never changes: one file on disk, linked into every snapshot
    live = {p.name: p.stat().st_ino for p in (tmp_path / "replay" / "episodes").glob("*.mcap")}
    demo_bag = snaps / "replay_000000512" / "episodes" / "ep00000001_r0000.mcap"
    assert demo_bag.stat().st_ino == live["ep00000001_r0000.mcap"] and demo_bag.stat().st_nlink >= 3
    assert any(dv for _, dv in seen.values()) and len({str(v) for v in seen.values()}) > 1  # the buffers moved
    assert cli(["buffers", str(snaps / "replay_000000256")]) == 0
    rows = capsys.readouterr().out.splitlines()[2:]
    assert [r.split()[0] for r in rows] == ["D_V"] * len(seen[256][1]) + ["D_R"] * len(seen[256][0])
    assert [r for r in rows if r.startswith("D_R")][0].split()[:3] == ["D_R", "1", "demo"]


@pytest.mark.parametrize("config", ["sparse_lunar_lander.yaml", "one_box_easy_mini.yaml"])
def test_resume_restarts_the_episodes_of_envs_whose_state_cannot_be_pickled(tmp_path, config):
    """Box2D (EzPickle: a fresh env) and PyBullet (a client of this process) envs: the checkpoint
    has no running world, and --resume restarts their episodes from the saved store."""
    small = ["num_envs=2", "ppo.num_steps=16", "ppo.num_minibatches=1", "ppo.epochs=1", "log.checkpoint_every=1"]
    first = Trainer(cfg_for(config, tmp_path, *small, "total_frames=64"))
    first.run()
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["world"] is None
    resumed = Trainer(cfg_for(config, tmp_path, *small, "total_frames=96"))
    resumed.load_checkpoint()
    assert resumed.learner.updates == 2
    # the live record (success window, counts) goes on, though the episodes restart
    assert resumed.coord.live_state() == first.coord.live_state() and resumed.coord.live_frames > 0
    # and the source choice goes on with the RNG it had, not from a new seed
    assert resumed.coord.scheduler.state_dict() == first.coord.scheduler.state_dict()
    resumed.run()
    assert resumed.learner.updates == 3 and len(resumed.store.demos()) >= 1
    # and the restarted episodes start from new positions, not from the first sitting's again
    fresh = Trainer(cfg_for(config, tmp_path / "fresh", *small, "total_frames=64"))
    probe = Trainer(cfg_for(config, tmp_path, *small, "total_frames=96"))
    probe.load_checkpoint()
    try:
        for k in range(2):
            assert not np.array_equal(probe.lives[k].start().obs, fresh.lives[k].start().obs), k
    finally:
        fresh.close()
        probe.close()


def test_live_seeds_are_the_sim_nodes_and_new_for_a_resumed_sitting():
    from ppod_ros.algo.sources import live_seeds

    cfg = load_config(None, ["seed=3"])
    assert live_seeds(cfg, [0, 5]) == {0: 3000, 5: 3005}
    later, other = live_seeds(cfg, range(4), sitting=7), live_seeds(cfg, range(4), sitting=8)
    assert later == live_seeds(cfg, range(4), sitting=7)  # reproducible
    assert len(set(later.values()) | set(other.values()) | set(range(3000, 3004))) == 12


def test_success_by_box_layout_counts_each_layout_of_the_episodes():
    from ppod_ros.tools.evaluate import by_boxes

    starts = [[[5.0, 5.0]], [[15.0, 5.0]], [[5.0, 5.0]], None, [[5.0, 15.0], [15.0, 15.0]]]
    got = by_boxes(starts, [True, False, False, True, True])
    assert got == {
        "(15, 5)": {"episodes": 1, "successes": 0},
        "(5, 15); (15, 15)": {"episodes": 1, "successes": 1},
        "(5, 5)": {"episodes": 2, "successes": 1},
    }


def test_a_run_that_ends_mid_rollout_resumes_from_its_last_update(tmp_path):
    """The final checkpoint of a budget that is no multiple of a rollout does not keep the
    unfinished rollout's rows, so it does not count their frames either: the resumed run's updates
    come at whole rollouts, as in an uninterrupted run."""
    n, T = 4, 32
    base = ["ppo.num_steps=32", "ppo.num_minibatches=2", "ppo.epochs=1", f"num_envs={n}", "log.checkpoint_every=0"]
    part = Trainer(cfg_for("test_corridor.yaml", tmp_path, *base, f"total_frames={2 * n * T + 40}"))
    part.run()
    assert part.learner.updates == 2 and 2 * n * T < part.learner.frames < 3 * n * T  # a third rollout begun
    resumed = Trainer(cfg_for("test_corridor.yaml", tmp_path, *base, f"total_frames={4 * n * T}"))
    resumed.load_checkpoint()
    assert resumed.learner.frames == 2 * n * T
    resumed.run()
    assert resumed.learner.updates == 4 and resumed.learner.frames == 4 * n * T
    assert [h["frames"] for h in resumed.logger.history] == [k * n * T for k in (1, 2, 3, 4)]
