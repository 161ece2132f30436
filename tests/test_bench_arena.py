"""bench/arena_benchmark.py: a run carried over two sittings, its summary, and the per-update replay share."""

from __future__ import annotations

import json

import pytest
from conftest import load_bench  # tests/ is on the path


@pytest.fixture(scope="module")
def bench():
    return load_bench("arena_benchmark")


def test_replay_share_is_per_update_and_survives_a_counter_restart(bench):
    history = [
        {"frames": 100, "live_frames": 80, "replayed_frames": 20},  # 20 of 100
        {"frames": 200, "live_frames": 130, "replayed_frames": 70},  # 50 of 100
        {"frames": 300, "live_frames": 230, "replayed_frames": 70},  # 0 of 100
        # a resume rebuilt the coordinator: the counters start again from 0
        {"frames": 400, "live_frames": 75, "replayed_frames": 25},  # 25 of 100
        {"frames": 500, "live_frames": 75, "replayed_frames": 25},  # nothing played: unknown
        {"frames": 600},  # no counters in the row
    ]
    bench.replay_shares(history)
    assert [h.get("replay_share") for h in history] == [0.2, 0.5, 0.0, 0.25, None, None]
    assert bench._mean_last(history, "replay_share", n=4) == pytest.approx(0.125)  # unknowns left out


def test_a_run_over_two_sittings_appends_its_curve_and_summarises(bench, tmp_path, capsys):
    small = ["num_envs=2", "ppo.num_steps=32", "ppo.num_minibatches=1", "ppo.epochs=1", "replay.phi=0.3"]
    args = ["--task", "test_corridor", "--methods", "ppod", "--seeds", "0", "--snapshot-every", "0"]
    args += ["--checkpoint-every", "1", "--out", str(tmp_path), *(a for s in small for a in ("--set", s))]
    assert bench.main([*args, "--frames", "128"]) == 0
    first = json.loads((tmp_path / "ppod_s0.json").read_text())
    assert first["frames"] == 128 and len(first["history"]) == 2
    assert bench.main([*args, "--frames", "256"]) == 0  # a second sitting: --resume from the checkpoint
    run = json.loads((tmp_path / "ppod_s0.json").read_text())
    assert "--resume" in run["command"] and run["frames"] == 256
    frames = [h["frames"] for h in run["history"]]
    assert frames == [64, 128, 192, 256] and run["history"][:2] == first["history"]
    times = [h["time"] for h in run["history"]]
    assert times == sorted(times) and run["train_time_s"] == times[-1]
    assert all(0.0 <= h["replay_share"] <= 1.0 for h in run["history"])
    probs = [h["replay_prob"] for h in run["history"] if h["replay_prob"] == h["replay_prob"]]  # NaN: no replay
    assert probs and all(0.0 < p <= 1.0 for p in probs) and all(h["approx_kl_live"] >= 0 for h in run["history"])
    summary = json.loads((tmp_path / "summary.json").read_text())["methods"]["ppod"]
    assert summary["frames"] == [256] and summary["seeds"] == [0] and len(summary["final_success"]) == 1
    assert len(summary["frames_to_0.5"]) == 1 and len(summary["replay_share_last_20_updates"]) == 1
    assert bench.main([*args, "--frames", "256"]) == 0  # nothing to go: kept as it is
    assert "already at 256 frames" in capsys.readouterr().out
    # a run trained with another arena camera (one begun before the camera's fix) is not carried on
    from ppod_ros.envs.arena import CAMERA_VERSION

    camera = tmp_path / "runs" / "ppod_s0.camera.json"
    assert json.loads(camera.read_text()) == {"camera": CAMERA_VERSION} and run["camera"] == CAMERA_VERSION
    camera.unlink()
    with pytest.raises(SystemExit, match="trained with arena camera 1"):
        bench.main([*args, "--frames", "320"])


def test_frames_to_a_level_needs_a_full_window(bench):
    history = [
        {"frames": 10, "success_rate": 1.0, "live_episodes": 3},  # 3 of 3: not a full window
        {"frames": 20, "success_rate": 0.4, "live_episodes": 120},
        {"frames": 30, "success_rate": 0.6, "live_episodes": 160},
        {"frames": 40, "success_rate": float("nan"), "live_episodes": 170},
    ]
    assert bench.frames_to(history, 0.5) == 30 and bench.frames_to(history, 0.3) == 20
    assert bench.frames_to(history, 0.7) is None
    assert bench.frames_to([{"frames": 5, "success_rate": 0.9}], 0.5) == 5  # a history without counts


def test_the_success_band_counts_only_the_seeds_that_reached_each_point(bench):
    long = {"frames": 200, "history": [{"frames": 100, "success_rate": 0.2}, {"frames": 200, "success_rate": 0.6}]}
    short = {"frames": 100, "history": [{"frames": 100, "success_rate": 0.8}]}
    grid, mean, lo, hi = bench.success_band([long, short], points=3)
    assert list(grid) == [0.0, 100.0, 200.0]
    assert mean == pytest.approx([0.0, 0.5, 0.6])  # at 200 only the longer run: not (0.6 + 0.8) / 2
    assert lo == pytest.approx([0.0, 0.2, 0.6]) and hi == pytest.approx([0.0, 0.8, 0.6])


def test_the_band_label_says_how_many_seeds_go_past_the_shortest(bench):
    assert bench.band_label("ppod", [1_000_000]) == "ppod (1 seed)"
    assert bench.band_label("ppod", [1_001_472, 1_000_448]) == "ppod (2 seeds)"  # the same budget
    assert bench.band_label("ppod", [2_500_000, 1_000_000, 2_500_000]) == "ppod (3 seeds; 2 past 1 M)"
