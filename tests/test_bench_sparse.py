"""bench/sparse_benchmark.py: the late mean of a success curve, the best rho of a sweep, and a
sweep's summary from saved runs."""

from __future__ import annotations

import json

import pytest
from conftest import load_bench  # tests/ is on the path


@pytest.fixture(scope="module")
def bench():
    return load_bench("sparse_benchmark")


def test_late_mean_averages_the_last_tenth_and_skips_missing_rates(bench):
    curve = [[100, 0.0], [850, 0.2], [905, 0.5], [950, float("nan")], [1000, 0.7]]
    assert bench.late_mean(curve, 1000) == pytest.approx(0.6)  # 0.5 and 0.7: after 900 frames
    assert bench.late_mean(curve, 1000, share=0.2) == round((0.2 + 0.5 + 0.7) / 3, 4)  # kept to 4 places
    assert bench.late_mean([[100, 0.1]], 1000) is None


def test_best_rho_is_the_highest_mean_and_ties_go_to_the_smaller(bench):
    assert bench.best_rho({"0.1": 0.5, "0.3": 0.7, "0.5": 0.6}) == 0.3
    assert bench.best_rho({"0.5": 0.7, "0.1": 0.7, "0.3": 0.2}) == 0.1


def test_a_sweeps_summary_has_each_rho_and_its_late_mean(bench, tmp_path):
    for rho, rates in ((0.1, [0.2, 0.4, 0.6]), (0.3, [0.1, 0.8, 0.5])):
        run = {
            "method": "ppod",
            "seed": 0,
            "rho": rho,
            "wall_s": 1.0,
            "final_success": rates[-1],
            "final_return": rates[-1],
            "curve": [[f, r] for f, r in zip((400, 950, 1000), rates, strict=True)],
            "return_curve": [[f, r] for f, r in zip((400, 950, 1000), rates, strict=True)],
        }
        (tmp_path / f"ppod_rho{rho:g}_s0.json").write_text(json.dumps(run))
    s = bench.summarise(tmp_path, ["ppod"], [0], 1000, 0.85, rhos=[0.1, 0.3])
    entry = s["methods"]["ppod"]
    assert entry["sweep"] == {"0.1": 0.6, "0.3": 0.5} and entry["best_rho"] == 0.1
    assert entry["by_rho"]["0.3"]["success_last_tenth"] == [pytest.approx(0.65)]
    assert "warning" not in entry and (tmp_path / "success.png").is_file()


def test_the_summary_has_the_evaluation_at_the_mode_where_a_run_has_one(bench, tmp_path):
    for seed in (0, 1):
        run = {"method": "ppod", "seed": seed, "rho": 0.1, "wall_s": 1.0, "final_success": 0.5, "final_return": 0.5}
        run["curve"] = run["return_curve"] = [[1000, 0.5]]
        (tmp_path / f"ppod_s{seed}.json").write_text(json.dumps(run))
    (tmp_path / "eval").mkdir()
    endings = {"success": 9, "failed": 0, "time_limit": 1}
    ev = {"success_rate": 0.9, "episodes": 10, "endings": endings}
    (tmp_path / "eval" / "ppod_s1.json").write_text(json.dumps(ev))
    entry = bench.summarise(tmp_path, ["ppod"], [0, 1], 1000, 0.85)["methods"]["ppod"]
    assert entry["eval_success"] == [None, 0.9] and entry["eval_endings"] == [None, endings]
    assert entry["eval_episodes"] == [10]
    (tmp_path / "eval" / "ppod_s1.json").unlink()
    assert "eval_success" not in bench.summarise(tmp_path, ["ppod"], [0, 1], 1000, 0.85)["methods"]["ppod"]


def test_a_later_invocation_summarises_every_saved_run_not_only_its_own(bench, tmp_path):
    def save(key, method, seed, rate):
        run = {"method": method, "seed": seed, "rho": 0.1, "wall_s": 1.0, "final_success": rate, "final_return": rate}
        run["curve"] = run["return_curve"] = [[1000, rate]]
        (tmp_path / f"{key}.json").write_text(json.dumps(run))

    save("ppod_s0", "ppod", 0, 0.5)
    save("ppod_s1", "ppod", 1, 0.7)
    save("ppo_s0", "ppo", 0, 0.0)
    save("ppo_bc_nobuf_rho0.3_s2", "ppo_bc_nobuf", 2, 0.2)
    (tmp_path / "ppod_s0.log.json").write_text("{}")  # not a run's stem
    assert bench.saved_runs(tmp_path) == (["ppod", "ppo", "ppo_bc_nobuf"], [0, 1, 2])
    bench.main(["--methods", "ppod", "--seeds", "1", "--frames", "1000", "--summarise-only", "--out", str(tmp_path)])
    methods = json.loads((tmp_path / "summary.json").read_text())["methods"]
    assert methods["ppod"]["seeds"] == [0, 1] and methods["ppod"]["final_success"] == [0.5, 0.7]
    assert methods["ppo"]["seeds"] == [0]  # a method this invocation did not name stays in the summary
