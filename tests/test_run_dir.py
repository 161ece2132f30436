"""A new run does not silently replace an earlier one in its run_dir: ``ppod train`` and ``ppod
launch`` refuse it unless told to resume it (``--resume``) or to replace it (``--overwrite``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ppod_ros.core.config import ConfigError, load_config
from ppod_ros.experiment import RUN_OUTPUTS, claim_run_dir
from ppod_ros.tools import launch
from ppod_ros.trainer import main as train_main

REPO = Path(__file__).resolve().parents[1]
CORRIDOR = str(REPO / "config" / "test_corridor.yaml")


def test_claim_refuses_a_folder_holding_a_run_unless_resumed_or_overwritten(tmp_path):
    assert claim_run_dir(tmp_path / "new", resume=False, overwrite=False) == []  # nothing there
    (tmp_path / "tb").mkdir()
    assert claim_run_dir(tmp_path, resume=False, overwrite=False) == []  # logs alone are no run
    (tmp_path / "checkpoint.pt").write_bytes(b"ck")
    (tmp_path / "replay").mkdir()
    (tmp_path / "replay" / "index.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"holds a run already \(checkpoint.pt, replay/index.json\).*--overwrite"):
        claim_run_dir(tmp_path, resume=False, overwrite=False)
    assert claim_run_dir(tmp_path, resume=True, overwrite=False) == []  # resuming it: all kept
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"ck"
    with pytest.raises(ConfigError, match="choose one"):
        claim_run_dir(tmp_path, resume=True, overwrite=True)
    # a folder that holds more than a run (say --run-dir ~) is not emptied by --overwrite
    (tmp_path / "my_notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"holds more than a run \(my_notes.txt\)"):
        claim_run_dir(tmp_path, resume=False, overwrite=True)
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "my_notes.txt").exists()
    (tmp_path / "my_notes.txt").unlink()
    (tmp_path / ".checkpoint.pt.tmp").write_bytes(b"half")  # an interrupted atomic write
    assert claim_run_dir(tmp_path, resume=False, overwrite=True) == [
        ".checkpoint.pt.tmp",
        "checkpoint.pt",
        "replay",
        "tb",
    ]
    assert not any(tmp_path.iterdir())
    assert "replay" in RUN_OUTPUTS and "my_notes.txt" not in RUN_OUTPUTS


def test_ppod_train_twice_into_one_run_dir_is_refused_and_keeps_the_first_run(tmp_path, capsys):
    args = [CORRIDOR, "--run-dir", str(tmp_path), "--no-progress", "--frames", "256"]
    args += ["--set", "ppo.num_steps=32", "--set", "num_envs=4", "--set", "log.tensorboard=false"]
    assert train_main(args) == 0
    first = (tmp_path / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    assert train_main(args) == 2
    err = capsys.readouterr().err
    assert "holds a run already" in err and "--resume continues it" in err
    assert (tmp_path / "checkpoint.pt").read_bytes() == first
    assert train_main([*args, "--overwrite"]) == 0
    assert "--overwrite: removed" in capsys.readouterr().err
    assert train_main([*args, "--frames", "384", "--resume"]) == 0  # continuing it is not refused
    with pytest.raises(SystemExit):  # one or the other
        train_main([*args, "--resume", "--overwrite"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_ppod_launch_into_a_run_dir_holding_a_run_is_refused_before_any_node_starts(tmp_path, monkeypatch, capsys):
    started = []
    monkeypatch.setattr(launch.Launcher, "run", lambda self, install_signals=True: started.append(self) or 0)
    (tmp_path / "summary.json").write_text("{}")
    argv = [CORRIDOR, "--run-dir", str(tmp_path)]
    assert launch.main(argv) == 2 and not started
    assert "holds a run already (summary.json)" in capsys.readouterr().err
    assert not (tmp_path / "launch_params.yaml").exists()  # nothing written
    assert launch.main([*argv, "--nodes", "sim"]) == 0  # a machine that only simulates trains nothing here
    assert launch.main([*argv, "--resume"]) == 0 and len(started) == 2
    assert load_config(tmp_path / "launch_params.yaml").ros.resume is True
    assert launch.main([*argv, "--overwrite"]) == 0 and not (tmp_path / "summary.json").exists()
