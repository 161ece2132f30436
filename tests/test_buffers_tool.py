"""``ppod buffers``: the table and picture of a saved replay store (D_V by priority, D_R FIFO)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ppod_ros.algo.replay import ReplayStore
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.episode import Episode
from ppod_ros.tools import buffers
from ppod_ros.tools.cli import main as ppod


def _episode(T: int, ret: float, values, kind: str = "image") -> Episode:
    rng = np.random.default_rng(T)
    obs = rng.integers(0, 256, (T + 1, 8, 8, 3), dtype=np.uint8) if kind == "image" else rng.normal(size=(T + 1, 4))
    rewards = np.zeros(T)
    rewards[-1] = ret
    term = np.zeros(T, bool)
    term[-1] = True
    return Episode(
        obs=obs,
        actions=np.zeros((T, 1)),
        rewards=rewards,
        terminated=term,
        truncated=np.zeros(T, bool),
        logps=np.zeros(T),
        values=np.asarray(values, dtype=np.float64),
        meta={"task": "unit", "success": ret > 0},
    )


def _saved_store(tmp_path, kind: str = "image"):
    store = ReplayStore(ReplayConfig(rho=0.2, phi=0.3, dv_capacity=5, dr_capacity=6), seed=0)
    store.add_demo(_episode(4, 1.0, [np.nan] * 5, kind))
    # failures: V peaks at t = 2 (0.9), t = 0 (0.3) and t = 4 (0.6); one has no values at all
    store.add_episode(_episode(5, 0.0, [0.1, 0.2, 0.9, 0.4, 0.0, 0.1], kind))
    store.add_episode(_episode(5, 0.0, [0.3, 0.2, 0.1, np.nan, 0.0, 0.2], kind))
    store.add_episode(_episode(5, 0.0, [0.0, 0.1, 0.2, 0.3, 0.6, np.nan], kind))
    store.add_episode(_episode(6, 0.0, [np.nan] * 7, kind))
    store.add_episode(_episode(3, 1.0, [0.5, 0.7, 0.8, 0.95], kind))  # a success: D_R
    run = tmp_path / "run"
    store.save(run / "replay")
    return run, store


def test_table_orders_dv_by_priority_and_gives_the_sampling_chances(tmp_path, capsys):
    run, store = _saved_store(tmp_path)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (run / "replay").rglob("*"))
    assert ppod(["buffers", str(run), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["episodes"]
    dv = [r for r in rows if r["buffer"] == "D_V"]
    dr = [r for r in rows if r["buffer"] == "D_R"]
    assert [r["max_value"] for r in dv[:3]] == pytest.approx([0.9, 0.6, 0.3])
    assert [r["t_max_value"] for r in dv] == [2, 4, 0, None]
    assert dv[3]["max_value"] is None
    # P(i) follows the priorities (alpha 10) and sums to one over D_V
    probs = [r["p_in_buffer"] for r in dv]
    assert sum(probs) == pytest.approx(1.0)
    assert probs == sorted(probs, reverse=True) and probs[0] > probs[1] > probs[2]
    assert dict(zip(store.dv_ids(), store.dv_probabilities())) == pytest.approx({r["id"]: r["p_in_buffer"] for r in dv})
    # D_R: the demonstration first (FIFO), then the success; drawn uniformly
    assert [(r["demo"], r["length"], r["success"]) for r in dr] == [(True, 4, True), (False, 3, True)]
    assert [r["p_in_buffer"] for r in dr] == [0.5, 0.5]
    # the next episode: rho for D_R, phi for D_V (one success annealed them to 0.26 and 0.24)
    assert [r["p_next"] for r in dr] == pytest.approx([0.13, 0.13])
    assert sum(r["p_next"] for r in dv) == pytest.approx(0.24)
    assert out["partial"] is False
    # the success ends in a terminal state: its V(s_T) = 0.95 is left out, as in the priorities
    assert dr[1]["max_value"] == pytest.approx(0.8) and dr[1]["t_max_value"] == 2
    assert out["stats"]["dr_size"] == 2 and out["stats"]["dv_size"] == 4
    # read only: the replay folder is as it was
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (run / "replay").rglob("*")) == before


@pytest.mark.parametrize("kind", ["image", "vector"])
def test_picture_and_text_table(tmp_path, capsys, kind):
    run, _ = _saved_store(tmp_path, kind)
    png = tmp_path / "pics" / "buffers.png"
    assert buffers.main([str(run / "replay"), "--out", str(png), "--frames", "3", "--episodes", "2"]) == 0
    text = capsys.readouterr().out.splitlines()
    # one success annealed the schedule: phi/5 moved from phi to rho, D_V's capacity fell by one
    assert text[0] == "rho 0.260  phi 0.240  |D_R| 2  |D_V| 4 (capacity 4)  successes 1  demos 1"
    assert [line.split()[0] for line in text[2:]] == ["D_V"] * 4 + ["D_R"] * 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_empty_buffers_give_valid_json_and_no_picture(tmp_path, capsys):
    store = ReplayStore(ReplayConfig(rho=0.2, phi=0.0, dv_capacity=5, dr_capacity=6), seed=0)
    store.save(tmp_path / "replay")
    assert buffers.main([str(tmp_path), "--json"]) == 0
    text = capsys.readouterr().out
    assert "NaN" not in text  # the empty D_V's priority range is null, not JSON's missing NaN
    out = json.loads(text)
    assert out["episodes"] == [] and out["stats"]["dv_priority_max"] is None
    assert buffers.main([str(tmp_path), "--out", str(tmp_path / "b.png")]) == 1
    assert "both buffers are empty" in capsys.readouterr().err and not (tmp_path / "b.png").exists()
    # D_R only: the demonstration, drawn with its (unknown) values
    store.add_demo(_episode(4, 1.0, [np.nan] * 5))
    store.save(tmp_path / "replay")
    assert buffers.main([str(tmp_path), "--out", str(tmp_path / "b.png")]) == 0
    rows = capsys.readouterr().out.splitlines()[2:]
    assert len(rows) == 1 and rows[0].split()[:4] == ["D_R", "1", "demo", "4"] and rows[0].split()[5:7] == ["-", "-"]
    assert (tmp_path / "b.png").stat().st_size > 0


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert ppod(["buffers", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "no saved replay store here" in err and str(tmp_path / "empty") in err
    run, _ = _saved_store(tmp_path)
    assert buffers.main([str(run), "--frames", "0"]) == 2
    assert "must be at least 1" in capsys.readouterr().err


def test_a_store_caught_mid_save_is_read_again_and_a_partial_table_says_so(tmp_path, capsys, monkeypatch):
    run, _ = _saved_store(tmp_path)
    real, reads, failing = buffers.load_store, [], [1]

    def load(directory):
        store = real(directory)
        reads.append(store)
        if len(reads) <= failing[0]:  # a save replaced a bag between the index and its read
            store.load_problems.append("ep00000002_r0000.mcap: no such file")
        return store

    monkeypatch.setattr(buffers, "load_store", load)
    assert buffers.main([str(run), "--json"]) == 0  # the second read finds a consistent store
    assert len(reads) == 2 and json.loads(capsys.readouterr().out)["partial"] is False
    reads.clear()
    failing[0] = buffers.TRIES  # every read misses a bag: the table says it is partial
    assert buffers.main([str(run), "--json"]) == 0
    captured = capsys.readouterr()
    assert len(reads) == buffers.TRIES and json.loads(captured.out)["partial"] is True
    assert "1 entries are missing from the table" in captured.err
