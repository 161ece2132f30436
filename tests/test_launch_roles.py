"""`ppod launch` across machines without DDS: which processes a machine's part starts, and the
discovery environment it gets (widened only when asked)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

from ppod_ros.core.config import load_config
from ppod_ros.ros import environment as rosenv
from ppod_ros.tools import launch

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def cfg():
    return load_config(REPO / "config" / "test_corridor.yaml")


def _names(specs):
    return [s.name for s in specs]


def test_the_whole_stack_by_default(cfg):
    specs = launch.node_specs(cfg)
    assert _names(specs) == ["replay_node", "sim_node", "learner_node"]
    assert specs[1].extra == []  # every slot
    three = dataclasses.replace(cfg, ros=dataclasses.replace(cfg.ros, sim_processes=3))
    specs = launch.node_specs(three)
    assert _names(specs) == ["replay_node", "sim_node_0", "sim_node_1", "sim_node_2", "learner_node"]
    assert [s.extra for s in specs[1:4]] == [
        ["-p", "ros.first_slot:=0", "-p", "ros.num_slots:=3"],
        ["-p", "ros.first_slot:=3", "-p", "ros.num_slots:=3"],
        ["-p", "ros.first_slot:=6", "-p", "ros.num_slots:=2"],
    ]


def test_a_machine_runs_only_its_part_and_its_sims_are_named_by_their_slots(cfg):
    specs = launch.node_specs(cfg, launch.parse_roles("sim"), [4, 5, 6, 7])
    assert _names(specs) == ["sim_node_4_7"]
    assert specs[0].extra == ["-p", "ros.first_slot:=4", "-p", "ros.num_slots:=4"]
    two = dataclasses.replace(cfg, ros=dataclasses.replace(cfg.ros, sim_processes=2))
    assert _names(launch.node_specs(two, ("sim",), [4, 5, 6, 7])) == ["sim_node_4_5", "sim_node_6_7"]
    assert _names(launch.node_specs(cfg, launch.parse_roles("learner,replay_node"))) == ["replay_node", "learner_node"]
    with pytest.raises(ValueError, match="one range A-B"):
        launch.node_specs(cfg, ("sim",), [0, 1, 5])
    for bad in ("sim,gpu", ""):
        with pytest.raises(ValueError, match="subset of sim,replay,learner,discovery"):
            launch.parse_roles(bad)


def test_the_discovery_server_is_a_child_of_the_launcher_from_the_venv(cfg):
    with pytest.raises(ValueError, match="--discovery-server"):
        launch.node_specs(cfg, ("discovery", "replay"))
    specs = launch.node_specs(cfg, launch.parse_roles("replay,discovery"), server="10.0.0.1:11811")
    assert _names(specs) == ["discovery_server", "replay_node"]
    argv = specs[0].argv
    assert argv[0] == str(Path(sys.executable).parent / "fast-discovery-server")
    assert argv[1:] == ["-i", "0", "-l", "10.0.0.1", "-p", "11811"]
    assert str(Path(sys.prefix) / "lib") in specs[0].env["LD_LIBRARY_PATH"].split(":")


def test_discovery_stays_local_unless_asked_and_a_wide_environment_is_refused():
    base = rosenv.ros_environment({"PATH": "/bin"})
    assert rosenv.discovery_environment(base, "local")[rosenv.DISCOVERY_VAR] == "LOCALHOST"
    off = rosenv.ros_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"})
    assert rosenv.discovery_environment(off, "local")[rosenv.DISCOVERY_VAR] == "OFF"  # narrower: fine
    for wide in (
        {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"},
        {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"},
        {"ROS_STATIC_PEERS": "10.0.0.2"},
        {"ROS_DISCOVERY_SERVER": "10.0.0.1:11811"},
    ):
        with pytest.raises(ValueError, match="would widen DDS discovery"):
            rosenv.discovery_environment(rosenv.ros_environment(wide), "local")
    with pytest.raises(ValueError, match="would widen"):
        rosenv.discovery_environment(base, "local", peers=["10.0.0.2"])


def test_subnet_and_server_discovery_set_what_ros_and_fast_dds_read():
    base = rosenv.ros_environment({"ROS_DISCOVERY_SERVER": "stale:1"})
    env = rosenv.discovery_environment(base, "subnet", peers=["10.0.0.2", "10.0.0.3"])
    assert env[rosenv.DISCOVERY_VAR] == "SUBNET" and env["ROS_STATIC_PEERS"] == "10.0.0.2;10.0.0.3"
    assert "ROS_DISCOVERY_SERVER" not in env
    assert rosenv.describe_discovery(env) == "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, ROS_STATIC_PEERS=10.0.0.2;10.0.0.3"
    env = rosenv.discovery_environment(rosenv.ros_environment({}), "server", server="10.0.0.1")
    assert env["ROS_DISCOVERY_SERVER"] == "10.0.0.1:11811" and env[rosenv.DISCOVERY_VAR] == "SUBNET"
    assert rosenv.describe_discovery(env) == "discovery server 10.0.0.1:11811"
    from_env = rosenv.ros_environment({"ROS_DISCOVERY_SERVER": "10.0.0.9:5000"})
    assert rosenv.discovery_environment(from_env, "server")["ROS_DISCOVERY_SERVER"] == "10.0.0.9:5000"
    for bad, why in (
        (dict(mode="server"), "needs the server's address"),
        (dict(mode="server", server="a:1;b:2"), "one discovery server"),
        (dict(mode="server", server="h:99999"), "HOST\\[:PORT\\]"),
        (dict(mode="server", server="fe80::1"), "IPv6"),  # not read as host 'fe80:' and port 1
        (dict(mode="server", server="[::1]:11811"), "IPv6"),
        (dict(mode="server", server="h:1", peers=["x"]), "--peers goes with --discovery subnet"),
        (dict(mode="subnet", server="h:1"), "--discovery-server goes with --discovery server"),
        (dict(mode="wide"), "must be one of"),
    ):
        with pytest.raises(ValueError, match=why):
            rosenv.discovery_environment(rosenv.ros_environment({}), **bad)


def test_bad_roles_slots_and_discovery_are_one_line_and_exit_2(capsys, monkeypatch):
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    monkeypatch.delenv("ROS_STATIC_PEERS", raising=False)
    monkeypatch.delenv("ROS_DISCOVERY_SERVER", raising=False)
    config = str(REPO / "config" / "test_corridor.yaml")
    for argv, why in (
        ([config, "--nodes", "sim,brain"], "--nodes takes"),
        ([config, "--slots", "6-9"], "has 8 slots"),
        ([config, "--nodes", "replay", "--slots", "0-3"], "add sim to --nodes"),
        ([config, "--peers", "10.0.0.2"], "would widen"),
        ([config, "--discovery", "server"], "needs the server's address"),
    ):
        assert launch.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and why in err, err
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    assert launch.main([config]) == 2
    assert "pass --discovery subnet" in capsys.readouterr().err


def test_a_respawned_node_resumes_and_a_respawned_sim_starts_from_new_positions(cfg, tmp_path):
    from ppod_ros.algo.sources import live_seeds

    launcher = launch.Launcher(launch.node_specs(cfg), tmp_path / "params.yaml", {}, None, out=sys.stderr)
    first = {c.spec.name: launcher.command(c) for c in launcher.children}
    assert not any("ros.resume:=true" in a or "ros.restarts:=" in " ".join(a) for a in first.values())
    for c in launcher.children:
        c.respawns = 2
    again = {c.spec.name: launcher.command(c) for c in launcher.children}
    assert again["replay_node"][-2:] == again["learner_node"][-2:] == ["-p", "ros.resume:=true"]
    assert again["sim_node"][-2:] == ["-p", "ros.restarts:=2"] and "ros.resume:=true" not in again["sim_node"]
    # what the sim_node makes of it: every slot's seed new, and new at each restart
    seeds = [live_seeds(cfg, range(4), 0, r) for r in (0, 1, 2)]
    assert seeds[0] == {k: cfg.seed * 1000 + k for k in range(4)}
    assert len({s for d in seeds for s in d.values()}) == 12
    assert live_seeds(cfg, range(4), 5) != live_seeds(cfg, range(4), 5, 1)  # a resumed stack's sims, restarted


class _Learner:
    def __init__(self, updates: int):
        self.updates = updates

    def state_dict(self) -> dict:
        return {"updates": self.updates, "frames": 2048 * self.updates}


def test_a_stack_resumed_by_hand_gives_its_sims_new_start_positions(cfg, tmp_path, monkeypatch, capsys):
    from ppod_ros.algo.checkpoint import save_checkpoint

    run_dir = tmp_path / "run"
    resumed = dataclasses.replace(cfg, run_dir=str(run_dir), ros=dataclasses.replace(cfg.ros, resume=True))
    assert launch.resumed_sitting(resumed) == 0  # nothing saved yet: a fresh run's first positions
    run_dir.mkdir()
    save_checkpoint(run_dir / "checkpoint.pt", _Learner(37), history=[])
    assert launch.resumed_sitting(resumed) == 37  # the number `ppod train --resume` reseeds with
    assert launch.resumed_sitting(dataclasses.replace(resumed, ros=cfg.ros)) == 0  # not a resume
    mine = dataclasses.replace(resumed, ros=dataclasses.replace(resumed.ros, sitting=5))
    assert launch.resumed_sitting(mine) == 5  # the user's own number wins

    # through the command line: the parameter file every node reads carries it, and it is said
    monkeypatch.setattr(launch.Launcher, "run", lambda self, install_signals=True: 0)
    config = str(REPO / "config" / "test_corridor.yaml")
    argv = [config, "--set", f"run_dir={run_dir}", "--set", "ros.resume=true"]
    assert launch.main(argv) == 0
    assert load_config(run_dir / "launch_params.yaml").ros.sitting == 37
    assert "resumed at update 37" in capsys.readouterr().out
    assert launch.main([*argv, "--nodes", "replay,learner"]) == 0  # no sim here: nothing to reseed
    assert load_config(run_dir / "launch_params.yaml").ros.sitting == 0
