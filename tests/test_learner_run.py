"""The learner node's run without DDS (``LearnerRun``): which policy serves in each mode, the replay
node's numbers in the history, the checkpoint and summary at the end, the resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import ppod_ros.envs  # noqa: F401
from ppod_ros.algo.sources import LiveSlot
from ppod_ros.core.config import ConfigError, load_config
from ppod_ros.core.sessions.learner_run import STOPPED_EARLY, LearnerRun, replay_numbers
from ppod_ros.experiment import build

REPO = Path(__file__).resolve().parents[1]
SMALL = [
    "env_id=ppod_ros/Corridor-v0",
    "num_envs=2",
    "ppo.num_steps=32",
    "ppo.num_minibatches=2",
    "ppo.epochs=1",
    "total_frames=128",
    "log.tensorboard=false",
    "log.progress=false",
    f"demo_dir={REPO / 'ppod_ros' / 'data' / 'demos' / 'corridor'}",
]
REPLAY = ("ppod/replay_node", [("rho", "0.25"), ("dr_size", "3"), ("dv_priorities", "[0.5, null]")])


def _run(tmp_path: Path, *sets: str, log=None) -> LearnerRun:
    cfg = load_config(REPO / "config" / "test_corridor.yaml", [*SMALL, f"run_dir={tmp_path}", *sets])
    return LearnerRun(build(cfg, shares_machine=True), cfg.num_envs, log=log or (lambda _: None))


def _drive(run: LearnerRun, steps: int | None = None) -> int:
    """Live corridor episodes through ``run.learner``, every slot each turn, until it is done (or
    for ``steps`` turns); returns the steps handed in."""
    slots = [LiveSlot(run.exp.env(), seed=k) for k in range(2)]
    msgs = {k: s.start() for k, s in enumerate(slots)}
    n = 0
    while not run.done and (steps is None or n < 2 * steps):
        actions = run.learner.act(msgs)
        n += len(msgs)
        msgs = {k: slots[k].start() if slots[k].done else slots[k].step(a) for k, a in actions.items()}
    return n


def test_replay_numbers_are_the_replay_nodes_numbers_only():
    others = [("ppod/learner_node", [("frames", "7")]), ("ppod/sim_node", [("rho", "9")]), ("replay", [("phi", "9")])]
    got = replay_numbers([REPLAY, *others])
    assert got == {"rho": 0.25, "dr_size": 3.0}


def test_replay_numbers_with_a_scope_are_those_of_the_replay_node_serving_these_slots():
    """Two stacks in one domain, in namespaces /a and /b: each learner records its own replay
    node's rho, not the other's (both nodes are named ppod/replay_node)."""
    ours = ("ppod/replay_node", [("rho", "0.25"), ("slots_in", "/a/env")])
    theirs = ("ppod/replay_node", [("rho", "0.4"), ("slots_in", "/b/env")])
    assert replay_numbers([ours, theirs], scope="/a/env") == {"rho": 0.25}
    assert replay_numbers([theirs, ours], scope="/a/env") == {"rho": 0.25}
    assert replay_numbers([theirs, REPLAY], scope="/a/env") == {}  # no slots_in: not known to be ours


def test_training_records_the_replay_status_and_writes_checkpoint_and_summary(tmp_path):
    run = _run(tmp_path, "algo=ppod")
    assert not run.inference_only and run.offline is None
    run.on_status([REPLAY])
    assert run.exit_code == STOPPED_EARLY  # not started: stopped now, it has not finished
    steps = _drive(run)
    assert run.done and run.learner.updates == 2 and run.exit_code == 0
    assert [row["rho"] for row in run.logger.history] == [0.25, 0.25]  # the replay node's, not a default
    summary = run.finish(steps_in=steps, wall_s=1.5)
    assert summary["frames"] == 128 and summary["replay/rho"] == 0.25 and summary["replay/dr_size"] == 3.0
    assert summary["steps_in"] == steps and summary["wall_s"] == 1.5
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["frames"] == 128 and len(on_disk["history"]) == 2
    assert (tmp_path / "checkpoint.pt").is_file()

    lines: list[str] = []
    again = _run(tmp_path, "algo=ppod", "ros.resume=true", "total_frames=256", log=lines.append)
    assert again.learner.frames == 128 and len(again.logger.history) == 2
    assert any("resumed from" in line and "at 128 frames" in line for line in lines), lines


def test_a_run_stopped_early_keeps_a_checkpoint_and_writes_no_summary(tmp_path):
    run = _run(tmp_path, "algo=ppo")
    assert run.finish(0, 0.0) is None and not (tmp_path / "checkpoint.pt").exists()  # nothing trained
    run = _run(tmp_path, "algo=ppo")
    _drive(run, steps=40)  # past the first update, short of the budget
    assert not run.done and run.learner.frames > 0 and run.exit_code == STOPPED_EARLY == 130
    assert run.finish(80, 1.0) is None
    assert (tmp_path / "checkpoint.pt").is_file() and not (tmp_path / "summary.json").exists()


def test_resume_without_a_checkpoint_starts_fresh_and_says_so(tmp_path):
    lines: list[str] = []
    run = _run(tmp_path, "algo=ppo", "ros.resume=true", log=lines.append)
    assert run.learner.frames == 0
    assert any("no checkpoint at" in line and "starting fresh" in line for line in lines), lines


def test_bc_fits_then_evaluates_and_saves_its_model(tmp_path):
    run = _run(tmp_path, "algo=bc", "bc.epochs=2", "bc.eval_episodes=2")
    assert run.offline is not None and run.offline["demos"] == 1
    assert (tmp_path / "bc_model.pt").is_file()  # kept from the fit on, should the evaluation be cut short
    steps = _drive(run)
    assert run.exit_code == 0  # its evaluation is done
    summary = run.finish(steps, 2.0)
    assert summary["episodes"] == 2 and summary["demos"] == 1 and "final_bc_loss" in summary
    assert (tmp_path / "bc_model.pt").is_file() and not (tmp_path / "checkpoint.pt").exists()


def test_inference_only_serves_the_runs_policy_and_writes_nothing(tmp_path):
    with pytest.raises(ConfigError, match=r"ros.train false \(inference only\).*no checkpoint.pt or bc_model.pt"):
        _run(tmp_path, "algo=ppo", "ros.train=false")
    trained = _run(tmp_path, "algo=ppo")
    _drive(trained)
    trained.finish(0, 0.0)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    lines: list[str] = []
    run = _run(tmp_path, "algo=ppo", "ros.train=false", log=lines.append)
    assert run.inference_only and any("checkpoint.pt" in line for line in lines), lines
    served, want = run.learner.model.state_dict(), trained.learner.model.state_dict()
    assert served.keys() == want.keys() and all(torch.equal(served[k], want[k]) for k in want)
    _drive(run, steps=100)
    assert not run.done and run.exit_code == 0  # serves until stopped: being stopped is its end
    assert run.finish(200, 1.0) is None
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before


def test_the_run_logger_is_closed_even_when_the_final_save_fails(tmp_path, monkeypatch):
    run = _run(tmp_path, "algo=ppo")
    _drive(run)
    closed = []
    monkeypatch.setattr(run.logger, "close", lambda: closed.append(True))

    def broken(*_args, **_kw):
        raise OSError("disk full")

    monkeypatch.setattr(run.exp, "save_checkpoint", broken)
    with pytest.raises(OSError, match="disk full"):
        run.finish(0, 0.0)
    assert closed == [True] and not (tmp_path / "summary.json").exists()
