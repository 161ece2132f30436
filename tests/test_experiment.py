"""One factory for the trainer and every node: each algorithm runs in process and over ROS from the
same config, and both honour the same keys (``replay.add_successes: false`` keeps D_R at the demos)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ppod_launch  # tests/ is on the path

from ppod_ros.algo.replay import ReplayStore
from ppod_ros.core.config import ConfigError, load_config
from ppod_ros.core.registry import ALGORITHMS
from ppod_ros.experiment import build
from ppod_ros.trainer import train

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "test_corridor.yaml"
DEMOS = REPO / "ppod_ros" / "data" / "demos" / "corridor"
SMALL = ["ppo.num_steps=64", "num_envs=4", "log.tensorboard=false", "log.progress=false", f"demo_dir={DEMOS}"]
ONLINE = [name for name, a in ALGORITHMS.items() if a.online]
OFFLINE = [name for name, a in ALGORITHMS.items() if not a.online]


def _launch(node_procs, ros_domain, run_dir, *args):
    """``ppod launch`` of the small corridor config on the test's domain, with ``args`` added.
    ``ros.update_timeout=0``: these tests count whole updates, so no slot may ever be left out of
    one, not even a slot that a loaded machine starts late or stalls for a while."""
    return ppod_launch(node_procs, CONFIG, ros_domain, run_dir, *args, sets=[*SMALL, "ros.update_timeout=0"])


def _cfg(tmp_path: Path, algo: str, *extra: str):
    return load_config(CONFIG, [f"algo={algo}", f"run_dir={tmp_path}", "total_frames=768", *SMALL, *extra])


def test_registry_drives_the_factory(tmp_path):
    for name, algo in ALGORITHMS.items():
        exp = build(_cfg(tmp_path / name, name, "replay.rho=0.3"))
        store = exp.store()
        assert (store.rho > 0) == algo.replays, name
        assert (len(store.demos()) > 0) == algo.loads_demos, name
        if algo.online:
            learner = exp.learner(2)
            assert learner.ppo.bc_on_replays == algo.bc_on_replays, name
            assert (learner.reward_transform is not None) == (algo.reward == "gail"), name


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_algorithm_trains_in_process(tmp_path, algo):
    summary = train(_cfg(tmp_path, algo, "bc.epochs=2", "bc.eval_episodes=2"))
    if ALGORITHMS[algo].online:
        assert summary["updates"] == 3 and summary["frames"] == 768
    else:
        assert summary["demos"] == 1 and summary["episodes"] == 2
    assert (tmp_path / "summary.json").exists()


def test_add_successes_false_keeps_dr_at_the_demos_in_process(tmp_path):
    cfg = _cfg(tmp_path, "ppod", "replay.rho=0.5", "replay.add_successes=false", "total_frames=20000")
    summary = train(cfg)
    store = ReplayStore.load(tmp_path / "replay")
    assert summary["success_rate"] > 0  # live successes happened, and none of them joined D_R
    assert len(store.dr_episodes()) == len(store.demos()) == 1


@pytest.mark.ros
@pytest.mark.parametrize("algo", ONLINE)
def test_every_online_algorithm_trains_over_ros(node_procs, ros_domain, tmp_path, algo):
    run_dir = tmp_path / "run"
    launch = _launch(node_procs, ros_domain, run_dir, "--set", f"algo={algo}", "--frames", "768")
    launch.wait_for_output("frame budget reached", 240)
    assert launch.proc.wait(60) == 0  # the stack stops when the learner is done; the summary is written by then
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["updates"] == 3 and summary["frames"] == 768, summary
    import torch

    # every update's row has what the in-process trainer records, the critic on the demo included
    history = torch.load(run_dir / "checkpoint.pt", weights_only=False)["history"]
    assert len(history) == 3, history
    if ALGORITHMS[algo].loads_demos:
        assert all(np.isfinite(h["demo_value_max"]) for h in history), history
    else:
        assert all("demo_value_max" not in h for h in history), history


@pytest.mark.ros
@pytest.mark.parametrize("algo", OFFLINE)
def test_every_offline_algorithm_is_evaluated_over_ros(node_procs, ros_domain, tmp_path, algo):
    """BC fits on the demonstrations in the learner node, then its policy drives the simulator
    through the stack for bc.eval_episodes episodes, like ``ppod train``'s evaluation."""
    run_dir = tmp_path / "run"
    launch = _launch(
        node_procs, ros_domain, run_dir, "--set", f"algo={algo}", "--set", "bc.epochs=20", "--set", "bc.eval_episodes=6"
    )
    launch.wait_for_output("evaluation done", 240)
    assert launch.proc.wait(60) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["demos"] == 1 and summary["episodes"] == 6, summary
    assert summary["frames"] > 0 and 0.0 <= summary["success_rate"] <= 1.0
    assert (run_dir / "bc_model.pt").exists()


@pytest.mark.ros
def test_add_successes_false_keeps_dr_at_the_demos_over_ros(node_procs, ros_domain, tmp_path):
    run_dir = tmp_path / "run"
    launch = _launch(
        node_procs,
        ros_domain,
        run_dir,
        "--frames",
        "20000",
        "--set",
        "replay.rho=0.5",
        "--set",
        "replay.add_successes=false",
    )
    launch.wait_for_output("frame budget reached", 300)
    assert launch.proc.wait(60) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    store = ReplayStore.load(run_dir / "replay")
    assert summary["replay/success_rate"] > 0  # live successes happened, and none of them joined D_R
    assert len(store.dr_episodes()) == len(store.demos()) == 1


def test_demos_default_dir_is_the_shipped_data():
    from ppod_ros.tools.demos import default_dir

    assert default_dir("corridor") == DEMOS and any(DEMOS.glob("*.mcap"))


def test_resume_with_nothing_saved_starts_from_the_demos(tmp_path):
    """A replay node killed during its first save leaves episodes but no index: resuming starts
    from the demonstrations instead of refusing to start."""
    exp = build(_cfg(tmp_path, "ppod"))
    (exp.store_dir / "episodes").mkdir(parents=True)
    (exp.store_dir / "episodes" / ".ep00000001_r0000.mcap.tmp-1").write_bytes(b"half a bag")
    store = exp.store(resume=True)
    assert len(store.demos()) == 1 and len(store.dr_episodes()) == 1


@pytest.mark.parametrize("algo", ["ppod", "ppo_bc", "gail", "bc"])
def test_an_algorithm_that_learns_from_demos_refuses_to_start_without_usable_ones(tmp_path, algo):
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "demo_000.mcap").write_bytes(b"\x89MCAP0\r\nnot a bag")
    for demo_dir in (empty, tmp_path / "corrupt", ""):
        cfg = load_config(CONFIG, [f"algo={algo}", f"run_dir={tmp_path / 'run'}", f"demo_dir={demo_dir}"])
        with pytest.raises(ConfigError, match="demonstrations"):
            exp = build(cfg)
            exp.store()
            exp.learner(1)


def test_ppo_bc_with_a_value_buffer_says_that_it_clones_failures_too(tmp_path):
    lines: list[str] = []
    build(_cfg(tmp_path, "ppo_bc", "replay.phi=0.3"), log=lines.append).store()
    assert any("D_V's failures are replayed and cloned too" in line for line in lines), lines
    lines.clear()
    build(_cfg(tmp_path, "ppo_bc", "replay.phi=0"), log=lines.append).store()
    build(_cfg(tmp_path, "ppod", "replay.phi=0.3"), log=lines.append).store()
    assert not any("cloned" in line for line in lines), lines


def test_vanilla_ppo_runs_without_demos(tmp_path):
    cfg = load_config(CONFIG, ["algo=ppo", f"run_dir={tmp_path}", "demo_dir=", "total_frames=512", *SMALL[:4]])
    assert train(cfg)["frames"] == 512


def test_every_shipped_config_checkpoints():
    for f in sorted((REPO / "config").glob("*.yaml")):
        assert load_config(f).log.checkpoint_every > 0, f.name  # a restarted learner must not start over


def _cli(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "ppod_ros.tools.cli", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.parametrize("command", ["train", "launch"])
def test_bad_input_is_one_line_and_exit_2_before_anything_starts(tmp_path, command):
    for override, needle in (
        ("env_id=ppod_ros/NoSuchEnv-v0", "NoSuchEnv"),
        (f"demo_dir={tmp_path / 'missing'}", "is not a folder"),
    ):
        r = _cli(
            command,
            str(CONFIG),
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            override,
            *(["--no-progress"] if command == "train" else ["--domain-id", "199"]),
        )
        assert r.returncode == 2, r.stdout + r.stderr
        assert needle in r.stderr and "Traceback" not in r.stderr + r.stdout, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        if command == "launch":
            assert "started" not in r.stdout  # no node was started


def test_the_source_choice_continues_after_a_restart(tmp_path):
    """The replay node saves the scheduler's RNG with the store: a restarted node draws the sources
    the running one would have drawn next, instead of repeating its first draws."""
    cfg = _cfg(tmp_path, "ppod", "replay.rho=0.5")
    exp = build(cfg)
    store = exp.store()
    coord = exp.coordinator(store, 2)
    first = [coord.scheduler.choose(k % 2)[0] for k in range(20)]
    coord.persist()
    store.save(exp.store_dir)
    expected = [coord.scheduler.choose(k % 2)[0] for k in range(40)]
    restarted = exp.coordinator(exp.store(resume=True), 2)
    assert [restarted.scheduler.choose(k % 2)[0] for k in range(40)] == expected
    fresh = exp.coordinator(exp.store(), 2)  # without the saved state it starts over
    assert [fresh.scheduler.choose(k % 2)[0] for k in range(20)] == first
    assert "dr" in expected and "live" in expected


def test_load_policy_finds_the_runs_weights_and_names_a_bad_file(tmp_path):
    """``checkpoint.pt`` (online algorithms) first, else ``bc_model.pt`` (BC): the one loader of
    ``ppod eval`` and the inference-only learner node; a missing, foreign or misfitting file is a
    ConfigError naming it."""
    import torch

    exp = build(_cfg(tmp_path, "bc"))
    with pytest.raises(ConfigError, match="no checkpoint.pt or bc_model.pt"):
        exp.load_policy(exp.learner(1))
    trained = exp.learner(1)
    for p in trained.model.parameters():
        torch.nn.init.normal_(p)
    assert exp.save_bc_model(trained) == tmp_path / "bc_model.pt"
    fresh = exp.learner(1)
    assert exp.load_policy(fresh)["path"] == tmp_path / "bc_model.pt"
    for a, b in zip(fresh.model.state_dict().values(), trained.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    exp.save_checkpoint(exp.learner(1), [])  # both files: each run takes its own algorithm's
    assert exp.load_policy(fresh)["path"] == tmp_path / "bc_model.pt"
    assert build(_cfg(tmp_path, "ppo")).load_policy(fresh)["path"] == tmp_path / "checkpoint.pt"
    torch.save({"something": 1}, tmp_path / "foreign.pt")
    (tmp_path / "broken.pt").write_bytes(b"not a torch file")
    wide = build(_cfg(tmp_path, "bc", "model.hidden=[13]")).learner(1)
    for weights, match in (
        (tmp_path / "missing.pt", "missing.pt: no such file"),
        (tmp_path / "foreign.pt", "not a checkpoint, snapshot or BC model"),
        (tmp_path / "broken.pt", "cannot be read as a torch file"),
    ):
        with pytest.raises(ConfigError, match=match):
            exp.load_policy(fresh, weights)
    with pytest.raises(ConfigError, match="do not fit the run's model"):
        exp.load_policy(wide, tmp_path / "bc_model.pt")


def test_allocator_tuning_applies_on_glibc():
    import platform

    from ppod_ros.experiment import tune_allocator

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("allocator tuning is for glibc")
    assert tune_allocator() is True


def test_cli_sets_the_omp_spin_default_and_keeps_a_users_value(monkeypatch):
    from ppod_ros.tools import cli

    monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)
    assert cli.main(["--help"]) == 0
    assert os.environ["GOMP_SPINCOUNT"] == "1000"
    monkeypatch.setenv("GOMP_SPINCOUNT", "50")
    assert cli.main(["--help"]) == 0
    assert os.environ["GOMP_SPINCOUNT"] == "50"


def test_update_threads_auto_is_every_core_for_camera_tasks_and_the_acting_count_for_vectors():
    import gymnasium as gym

    from ppod_ros.experiment import update_threads

    img = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    vec = gym.spaces.Box(-1, 1, (8,))
    assert update_threads(load_config(None), img) == os.cpu_count()
    assert update_threads(load_config(None), vec) is None
    assert update_threads(load_config(None, ["torch_update_threads=3"]), vec) == 3


def test_the_history_time_goes_on_over_the_sittings_of_a_resumed_run(tmp_path):
    """A resumed run's rows continue the restored history's wall time instead of starting at 0."""
    import time
    from types import SimpleNamespace

    exp = build(_cfg(tmp_path, "ppo"))
    learner = SimpleNamespace(updates=8, frames=2048, fps=100.0, last_update_stats={})
    fresh = exp.run_logger()
    assert 0 <= fresh.record(learner, {})["time"] < 60
    resumed = exp.run_logger()
    resumed.history.extend([{"update": 6, "time": 900.0}, {"update": 7, "time": 1000.0}])  # as a checkpoint restores
    t0 = time.monotonic()
    first = resumed.record(learner, {})["time"]
    assert 1000.0 <= first <= 1000.0 + (time.monotonic() - resumed.t0)
    assert first < resumed.record(learner, {})["time"] <= 1000.0 + (time.monotonic() - resumed.t0)
    assert time.monotonic() - t0 < 60
