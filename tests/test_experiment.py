"""One factory for the trainer and every node: each algorithm runs in process and over ROS from the
same config, and both honour the same keys (``replay.add_successes: false`` keeps D_R at the demos)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from ppod_ros.algo.replay import ReplayStore
from ppod_ros.core.config import load_config
from ppod_ros.core.registry import ALGORITHMS
from ppod_ros.experiment import build
from ppod_ros.trainer import train

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "test_corridor.yaml"
DEMOS = REPO / "ppod_ros" / "data" / "demos" / "corridor"
SMALL = ["ppo.num_steps=64", "num_envs=4", "log.tensorboard=false", "log.progress=false", f"demo_dir={DEMOS}"]
ONLINE = [name for name, a in ALGORITHMS.items() if a.online]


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
    launch = node_procs(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "launch",
            str(CONFIG),
            "--domain-id",
            str(ros_domain),
            "--run-dir",
            str(run_dir),
            "--no-color",
            "--set",
            f"algo={algo}",
            "--frames",
            "768",
            *(a for o in SMALL for a in ("--set", o)),
        ],
        name="launch",
        ros_args=False,
    )
    launch.wait_for_output("frame budget reached", 240)
    assert launch.proc.wait(60) == 0  # the stack stops when the learner is done; the summary is written by then
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["updates"] == 3 and summary["frames"] == 768, summary


@pytest.mark.ros
def test_add_successes_false_keeps_dr_at_the_demos_over_ros(node_procs, ros_domain, tmp_path):
    run_dir = tmp_path / "run"
    launch = node_procs(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "launch",
            str(CONFIG),
            "--domain-id",
            str(ros_domain),
            "--run-dir",
            str(run_dir),
            "--no-color",
            "--frames",
            "20000",
            "--set",
            "replay.rho=0.5",
            "--set",
            "replay.add_successes=false",
            *(a for o in SMALL for a in ("--set", o)),
        ],
        name="launch",
        ros_args=False,
    )
    launch.wait_for_output("frame budget reached", 300)
    assert launch.proc.wait(60) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    store = ReplayStore.load(run_dir / "replay")
    assert summary["replay/success_rate"] > 0  # live successes happened, and none of them joined D_R
    assert len(store.dr_episodes()) == len(store.demos()) == 1
