"""The ros__parameters config format shared by the trainer and the nodes."""

import ast
import dataclasses
import inspect
import textwrap
from pathlib import Path

import pytest

from ppod_ros.core.config import (
    GROUPS,
    Config,
    ConfigError,
    ReplayConfig,
    coerce,
    effective_replay,
    flatten,
    from_dict,
    load_config,
    parameters,
    unflatten,
)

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
        assert isinstance(cfg, Config)
        assert cfg.env_id


def test_node_sections_merge_over_wildcard(tmp_path):
    p = write(
        tmp_path,
        """
        /**:
          ros__parameters:
            num_envs: 4
            ppo: {clip: 0.1}
        learner_node:
          ros__parameters:
            ppo: {lr: 0.5}
    """,
    )
    cfg = load_config(p)
    assert cfg.num_envs == 4
    assert cfg.ppo.clip == 0.1 and cfg.ppo.lr == 0.5
    assert cfg.ppo.epochs == Config().ppo.epochs


def test_unknown_key_is_an_error_naming_it(tmp_path):
    p = write(
        tmp_path,
        """
        /**:
          ros__parameters:
            ppo: {clipp: 0.1}
    """,
    )
    with pytest.raises(ConfigError, match="clipp"):
        load_config(p)


def test_overrides_and_flatten_roundtrip():
    cfg = load_config(None, ["ppo.lr=1e-4", "replay.rho=0.25", "seed=3"])
    assert cfg.ppo.lr == 1e-4 and cfg.replay.rho == 0.25 and cfg.seed == 3
    flat = flatten(cfg)
    assert flat["ppo.lr"] == 1e-4
    assert unflatten(flat) == cfg.to_dict()
    assert from_dict(unflatten(flat)) == cfg


def test_rho_phi_validated():
    with pytest.raises(ConfigError, match="rho"):
        load_config(None, ["replay.rho=0.7", "replay.phi=0.5"])


def test_vanilla_ppo_never_replays():
    cfg = load_config(None, ["algo=ppo", "replay.rho=0.3", "replay.phi=0.2"])
    r = effective_replay(cfg)
    assert isinstance(r, ReplayConfig)
    assert r.rho == 0.0 and r.phi == 0.0
    cfg = load_config(None, ["algo=ppod", "replay.rho=0.3"])
    assert effective_replay(cfg).rho == 0.3


def test_missing_file_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


def _raw_field_docstrings(cls):
    """The string literal under each field of ``cls``, as written (not whitespace-joined)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    return {
        prev.target.id: node.value.value
        for prev, node in zip(body, body[1:])
        if isinstance(prev, ast.AnnAssign)
        and isinstance(prev.target, ast.Name)
        and isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    }


def test_every_field_has_a_one_line_docstring():
    params = parameters()
    leaves = [p.name for p in params]
    expected = []
    for f in dataclasses.fields(Config):
        if f.name in GROUPS:
            expected += [f"{f.name}.{g.name}" for g in dataclasses.fields(GROUPS[f.name])]
        else:
            expected.append(f.name)
    assert leaves == expected  # every leaf of every group, in declaration order
    for p in params:
        assert p.doc.strip(), f"{p.name} has no docstring"
    for cls in (Config, *GROUPS.values()):
        raw = _raw_field_docstrings(cls)
        for f in dataclasses.fields(cls):
            if f.name in GROUPS and cls is Config:
                continue  # a group field is documented by its dataclass
            doc = raw.get(f.name, "")
            assert doc.strip(), f"{cls.__name__}.{f.name} has no docstring"
            assert "\n" not in doc.strip(), f"{cls.__name__}.{f.name}: docstring is not one line"


def test_coerce_float_from_string_and_rejects_non_integer():
    v = coerce(float, "1e-5", "ppo.lr")
    assert isinstance(v, float) and v == 1e-5
    with pytest.raises(ConfigError, match="ppo.num_steps"):
        coerce(int, 2.5, "ppo.num_steps")
    with pytest.raises(ConfigError, match="ppo.num_steps"):
        coerce(int, "abc", "ppo.num_steps")
    # through a file too: YAML 1.1 reads 1e-5 as a string
    cfg = from_dict({"ppo": {"lr": "1e-5"}})
    assert isinstance(cfg.ppo.lr, float) and cfg.ppo.lr == 1e-5
    with pytest.raises(ConfigError, match="ppo.epochs"):
        from_dict({"ppo": {"epochs": 1.5}})


def test_a_negative_sitting_or_restart_count_is_a_config_error():
    for key in ("ros.sitting", "ros.restarts"):
        with pytest.raises(ConfigError, match="ros.sitting and ros.restarts must be >= 0"):
            load_config(None, [f"{key}=-1"])
