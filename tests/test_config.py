"""The ros__parameters config format shared by the trainer and the nodes."""

import textwrap
from pathlib import Path

import pytest

from ppod_ros.core.config import ConfigError, DEFAULTS, effective_replay, flatten, load_config, unflatten

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def test_shipped_configs_load():
    files = sorted((ROOT / "config").glob("*.yaml"))
    assert files, "config/ has no files"
    for f in files:
        cfg = load_config(f)
        assert cfg["env_id"]


def test_node_sections_merge_over_wildcard(tmp_path):
    p = write(tmp_path, """
        /**:
          ros__parameters:
            num_envs: 4
            ppo: {clip: 0.1}
        learner_node:
          ros__parameters:
            ppo: {lr: 0.5}
    """)
    cfg = load_config(p)
    assert cfg["num_envs"] == 4
    assert cfg["ppo"]["clip"] == 0.1 and cfg["ppo"]["lr"] == 0.5
    assert cfg["ppo"]["epochs"] == DEFAULTS["ppo"]["epochs"]


def test_unknown_key_is_an_error_naming_it(tmp_path):
    p = write(tmp_path, """
        /**:
          ros__parameters:
            ppo: {clipp: 0.1}
    """)
    with pytest.raises(ConfigError, match="clipp"):
        load_config(p)


def test_overrides_and_flatten_roundtrip():
    cfg = load_config(None, ["ppo.lr=1e-4", "replay.rho=0.25", "seed=3"])
    assert cfg["ppo"]["lr"] == 1e-4 and cfg["replay"]["rho"] == 0.25 and cfg["seed"] == 3
    flat = flatten(cfg)
    assert flat["ppo.lr"] == 1e-4
    assert unflatten(flat) == cfg


def test_rho_phi_validated():
    with pytest.raises(ConfigError, match="rho"):
        load_config(None, ["replay.rho=0.7", "replay.phi=0.5"])


def test_vanilla_ppo_never_replays():
    cfg = load_config(None, ["algo=ppo", "replay.rho=0.3", "replay.phi=0.2"])
    r = effective_replay(cfg)
    assert r["rho"] == 0.0 and r["phi"] == 0.0
    cfg = load_config(None, ["algo=ppod", "replay.rho=0.3"])
    assert effective_replay(cfg)["rho"] == 0.3


def test_missing_file_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")
