"""One configuration format for the in-process trainer and the ROS 2 nodes.

Config files are ROS 2 parameter files (``ros__parameters`` YAML). The ``/**`` section applies to
every node; the sections ``sim_node``, ``replay_node`` and ``learner_node`` add to it (a node's own
section wins over ``/**``). The in-process trainer merges all of them, so an experiment runs
unchanged with or without ROS. Nested mappings are parameter groups: ``ppo: {clip: 0.2}`` is the ROS
parameter ``ppo.clip``.

Every key has a default in :data:`DEFAULTS`; an unknown key in a file is an error (typos must not
pass silently).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

NODE_SECTIONS = ("sim_node", "replay_node", "learner_node")


def _ros_defaults() -> dict:
    from ppod_ros.ros.environment import ROS_DEFAULTS  # plain data; rosenv imports nothing from ROS at module level

    return dict(ROS_DEFAULTS)

DEFAULTS: dict[str, Any] = {
    "task": "",  # name written into episode metadata; defaults to env_id
    "env_id": "ppod_ros/SparseLunarLander-v0",
    "env_kwargs": {},  # keyword arguments for gymnasium.make
    "num_envs": 8,
    "seed": 0,
    # ppod | ppo | ppo_bc | bc | gail  (ppo is ppod with rho = phi = 0)
    "algo": "ppod",
    "total_frames": 1_000_000,
    "run_dir": "runs/default",
    "demo_dir": "",  # folder of demonstration bags loaded into D_R
    "torch_threads": 0,  # 0: auto (1 for vector observations, torch default for images)
    "ppo": {
        "num_steps": 2048,
        "num_minibatches": 32,
        "epochs": 10,
        "clip": 0.2,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "lr": 3e-4,
        "adam_eps": 1e-5,
        "entropy_coef": 0.0,
        "value_coef": 0.5,
        "max_grad_norm": 0.5,
        "norm_adv": True,
        "bc_coef": 1.0,
        "lr_anneal": False,
    },
    "model": {
        "kind": "",  # mlp | cnn_gru; empty: mlp for vectors, cnn_gru for images
        "hidden": [64, 64],
        "activation": "tanh",
        "gru_hidden": 256,
        "log_std_init": 0.0,
        "frame_stack": 1,
    },
    "replay": {
        "rho": 0.0,
        "phi": 0.0,
        "dv_capacity": 50,  # |D_V|_0
        "dr_capacity": 51,  # |D_R|_0
        "alpha": 10.0,
        # nonneg: P(i) = p_i^alpha / sum p_k^alpha, shifting all p by -min(p) only if some p < 0
        # (paper: "shift ... so as to guarantee p_i >= 0"); min: always subtract min(p)
        "priority_shift": "nonneg",
        "protect_demos": True,
        "success_threshold": 0.0,
        "refresh_values": True,
        "add_successes": True,  # False: successes are not added to D_R (PPO+BC without the reward buffer)
        "save_every_episodes": 20,
    },
    "gail": {
        "lr": 3e-4,
        "epochs": 1,
        "batch_size": 256,
        "hidden": [64, 64],
    },
    "bc": {
        "epochs": 200,
        "batch_size": 256,
        "lr": 1e-3,
        "eval_episodes": 20,
    },
    # ROS-only settings (slot names, modes, timeouts); documented in ppod_ros/rosenv.py and docs/ros.md
    "ros": _ros_defaults(),
    "log": {
        "checkpoint_every": 10,  # updates
        "tensorboard": True,
        "progress": True,
        "window": 100,  # episodes in the moving success/return averages
    },
}


class ConfigError(ValueError):
    pass


def _merge(base: dict, extra: dict, where: str, strict: bool = True) -> dict:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if strict and key not in base:
            raise ConfigError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(base))})")
        if isinstance(base.get(key), dict) and key != "env_kwargs":
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: '{key}' must be a mapping")
            out[key] = _merge(base[key], value, f"{where}.{key}", strict)
        else:
            out[key] = _coerce(base.get(key), value, f"{where}.{key}")
    return out


def _coerce(default: Any, value: Any, where: str) -> Any:
    """Match the default's type: YAML 1.1 reads ``1e-5`` as a string, ROS users write ``lr: 1e-5``."""
    if isinstance(default, bool) or default is None:
        return copy.deepcopy(value)
    if isinstance(default, float) and isinstance(value, (int, float, str)) and not isinstance(value, bool):
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected a number, got '{value}'") from None
    if isinstance(default, int) and isinstance(value, str):
        try:
            return int(float(value)) if float(value).is_integer() else value
        except ValueError:
            raise ConfigError(f"{where}: expected an integer, got '{value}'") from None
    return copy.deepcopy(value)


def parse_value(text: str) -> Any:
    """Parse a command-line value the way a YAML parameter file would."""
    return yaml.safe_load(text)


def apply_overrides(cfg: dict, overrides: list[str] | dict | None) -> dict:
    """Apply ``group.key=value`` strings (or a flat dotted dict) to a nested config."""
    if not overrides:
        return cfg
    flat = {}
    if isinstance(overrides, dict):
        flat = dict(overrides)
    else:
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override '{item}' must look like group.key=value")
            k, v = item.split("=", 1)
            flat[k.strip()] = parse_value(v)
    return _merge(cfg, unflatten(flat), "override")


def add_override_arguments(ap) -> None:
    """The ``--set``/``--frames``/``--run-dir`` options shared by ``ppod train`` and ``ppod launch``."""
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="GROUP.KEY=VALUE",
                    help="override a parameter, e.g. --set ppo.lr=1e-4 (repeatable)")
    ap.add_argument("--frames", type=int, help="shortcut for --set total_frames=N")
    ap.add_argument("--run-dir", help="shortcut for --set run_dir=DIR")


def overrides_from_args(args) -> list[str]:
    overrides = list(args.overrides)
    if args.frames is not None:
        overrides.append(f"total_frames={args.frames}")
    if args.run_dir:
        overrides.append(f"run_dir={args.run_dir}")
    return overrides


def load_config(path: str | Path | None = None, overrides: list[str] | dict | None = None) -> dict:
    """Defaults, then the file's ``/**`` section, then every node section, then ``overrides``."""
    cfg = copy.deepcopy(DEFAULTS)
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file")
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
        if not isinstance(doc, dict):
            raise ConfigError(f"{path}: expected a mapping of node sections")
        for section in ("/**",) + NODE_SECTIONS:
            if section not in doc:
                continue
            body = doc[section] or {}
            params = body.get("ros__parameters", {}) if isinstance(body, dict) else None
            if not isinstance(params, dict):
                raise ConfigError(f"{path}: section '{section}' needs a ros__parameters mapping")
            cfg = _merge(cfg, params, f"{path}:{section}")
        unknown = set(doc) - {"/**", *NODE_SECTIONS}
        if unknown:
            raise ConfigError(f"{path}: unknown sections {sorted(unknown)}")
    cfg = apply_overrides(cfg, overrides)
    validate(cfg)
    if not cfg["task"]:
        cfg["task"] = cfg["env_id"]
    return cfg


def validate(cfg: dict) -> None:
    r = cfg["replay"]
    if cfg["algo"] not in ("ppod", "ppo", "ppo_bc", "bc", "gail"):
        raise ConfigError(f"algo must be one of ppod, ppo, ppo_bc, bc, gail (got '{cfg['algo']}')")
    if not (0.0 <= r["rho"] <= 1.0 and 0.0 <= r["phi"] <= 1.0 and r["rho"] + r["phi"] <= 1.0 + 1e-12):
        raise ConfigError(f"replay.rho and replay.phi must lie in [0, 1] with rho + phi <= 1 (got {r['rho']}, {r['phi']})")
    if r["phi"] > 0 and r["dv_capacity"] <= 0:
        raise ConfigError("replay.phi > 0 needs replay.dv_capacity > 0")
    if cfg["num_envs"] < 1:
        raise ConfigError("num_envs must be >= 1")
    p = cfg["ppo"]
    if p["num_steps"] < 1 or p["num_minibatches"] < 1:
        raise ConfigError("ppo.num_steps and ppo.num_minibatches must be >= 1")


def effective_replay(cfg: dict) -> dict:
    """Replay settings after the algorithm's own rules: vanilla PPO, BC and GAIL never replay."""
    r = dict(cfg["replay"])
    if cfg["algo"] in ("ppo", "bc", "gail"):
        r["rho"], r["phi"] = 0.0, 0.0
    return r


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Nested config -> ``{'ppo.clip': 0.2, ...}`` (``env_kwargs`` stays one YAML-string value)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and k != "env_kwargs":
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def unflatten(flat: dict[str, Any]) -> dict:
    out: dict = {}
    for name, v in flat.items():
        parts = name.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out
