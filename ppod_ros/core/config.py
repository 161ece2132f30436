"""The experiment configuration: every knob in one typed place, one default per key.

One dataclass per group, each field with its type, its default and a one-line docstring under it
(the docstrings are the parameter descriptions that ``ros2 param describe`` shows, and the tables
in docs/ros.md). Each component receives only its own group: the model gets :class:`ModelConfig`,
PPO gets :class:`PPOConfig`, the replay store :class:`ReplayConfig`, and so on.

Config files are ROS 2 parameter files (``ros__parameters`` YAML). The ``/**`` section applies to
every node; the sections ``sim_node``, ``replay_node`` and ``learner_node`` add to it (a node's own
section wins over ``/**``). The in-process trainer merges all of them, so an experiment runs
unchanged with or without ROS. Nested mappings are parameter groups: ``ppo: {clip: 0.2}`` is the ROS
parameter ``ppo.clip``. An unknown key is an error: typos must not pass silently.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import textwrap
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ppod_ros.core.registry import ALGORITHMS

NODE_SECTIONS = ("sim_node", "replay_node", "learner_node")


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key and the problem."""


@dataclass
class PPOConfig:
    """The PPO update (Table 2 / Appendix A of the paper give the per-task values)."""

    num_steps: int = 2048
    """rollout length per env slot between updates"""
    num_minibatches: int = 32
    """minibatches per epoch (recurrent policies: sequences are split by slot)"""
    epochs: int = 10
    """passes over each rollout"""
    clip: float = 0.2
    """PPO clip range epsilon"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    lr: float = 3e-4
    """Adam learning rate"""
    anneal_lr: bool = False
    """decay lr linearly to 0 at total_frames (CleanRL's anneal_lr; resuming to a larger budget raises it)"""
    adam_eps: float = 1e-5
    """Adam epsilon"""
    entropy_coef: float = 0.0
    """entropy bonus coefficient"""
    value_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """global gradient-norm clip"""
    norm_adv: bool = True
    """normalise advantages (over the whole rollout) before the minibatches are drawn"""
    bc_coef: float = 1.0
    """weight of the behaviour-cloning term on demonstration steps (ppo_bc only)"""


@dataclass
class ModelConfig:
    """The actor-critic network."""

    kind: str = ""
    """mlp | cnn_gru; empty: mlp for vector observations, cnn_gru for images"""
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    """hidden layer sizes of the MLP torso"""
    activation: str = "tanh"
    """MLP activation: tanh | relu"""
    gru_hidden: int = 256
    """GRU state size of the CNN+GRU model"""
    cnn_features: int = 512
    """features out of the Nature CNN (CNN+GRU model)"""
    cnn_precision: str = "float32"
    """float32 | bfloat16: the Nature CNN's arithmetic (bfloat16: autocast, for AMX or AVX512-BF16); GRU in float32"""
    log_std_init: float = 0.0
    """initial log standard deviation of a continuous policy"""
    frame_stack: int = 1
    """observations stacked along the last axis (refilled at every episode start)"""


@dataclass
class ReplayConfig:
    """D_R, D_V and the schedule of Eq. 5 (see ppod_ros/algo/replay.py)."""

    rho: float = 0.0
    """initial probability that an episode replays D_R"""
    phi: float = 0.0
    """initial probability that an episode replays D_V"""
    dv_capacity: int = 50
    """|D_V|_0, the initial capacity of the value buffer"""
    dr_capacity: int = 51
    """|D_R|_0, the initial capacity of the reward buffer"""
    alpha: float = 10.0
    """priority exponent: P(i) = p_i^alpha / sum_k p_k^alpha"""
    priority_shift: str = "nonneg"
    """nonneg: shift priorities by -min only if one is negative; min: always subtract the minimum"""
    protect_demos: bool = True
    """the original demonstrations are never evicted from D_R"""
    success_threshold: float = 0.0
    """an episode is a success iff its return is above this"""
    refresh_values: bool = True
    """a replayed D_V episode's stored values are refreshed with the current critic"""
    add_successes: bool = True
    """successful live episodes join D_R (false: PPO+BC without the reward buffer)"""
    save_every_episodes: int = 20
    """save the store every this many live episodes (0: only at the end)"""


@dataclass
class GailConfig:
    """The GAIL discriminator (algo gail)."""

    lr: float = 3e-4
    """discriminator Adam learning rate"""
    epochs: int = 1
    """discriminator passes over each rollout"""
    batch_size: int = 256
    """discriminator minibatch size"""
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    """discriminator hidden layer sizes"""
    activation: str = "tanh"
    """discriminator activation: tanh | relu"""
    grad_pen: float = 10.0
    """gradient-penalty weight (0: none)"""
    reward: str = "logit"
    """policy reward: logit, log D - log(1 - D) (the paper's code base) | positive, -log(1 - D) (Ho and Ermon)"""
    reward_clip: float = 10.0
    """clip of the reward: [-clip, clip] (logit), [0, clip] (positive)"""
    cnn_features: int = 256
    """features of the discriminator's CNN on image observations"""


@dataclass
class BCConfig:
    """Behaviour cloning on the demonstrations only (algo bc)."""

    epochs: int = 200
    """passes over the demonstrations"""
    batch_size: int = 256
    """minibatch size"""
    lr: float = 1e-3
    """Adam learning rate"""
    eval_episodes: int = 20
    """live episodes to evaluate the cloned policy on"""


@dataclass
class RosConfig:
    """The ROS layer itself: slots, modes, timeouts, the launcher (see docs/ros.md)."""

    slot_prefix: str = "env"
    """slot k lives in the namespace <slot_prefix><k> (relative to the node's namespace)"""
    first_slot: int = 0
    """sim_node: first slot this process hosts"""
    num_slots: int = -1
    """sim_node: how many slots it hosts; -1: first_slot .. num_envs-1"""
    sitting: int = 0
    """sim_node: 0 (no restarts) starts slot k from seed*1000+k, others from new positions; a resumed launch sets it"""
    restarts: int = 0
    """sim_node: how often the launcher has restarted it (the launcher sets it): new start positions each time"""
    mode: str = "lockstep"
    """sim_node: lockstep (steps on the learner's action) or realtime (tele-op: steps at rate_hz on cmd_vel)"""
    rate_hz: float = 10.0
    """sim_node, realtime mode: steps per second"""
    cmd_vel_timeout: float = 0.5
    """sim_node, realtime mode: a cmd_vel older than this (s) counts as no command"""
    preview_hz: float = 0.0
    """sim_node: rate of camera/preview (best effort, camera tasks only); 0: off"""
    resend_timeout: float = 2.0
    """sim_node, replay_node: re-publish a step not answered within this many seconds (also the heartbeat); 0: never"""
    lost_timeout: float = 15.0
    """replay_node: a live slot with nothing heard for this many seconds has lost its source"""
    slot_timeout: float = 60.0
    """replay_node: a slot with no progress for this many seconds has lost its source (not counted in a PPO update)"""
    diagnostics_period: float = 1.0
    """all nodes: seconds between /diagnostics messages; 0: none"""
    save_every_s: float = 120.0
    """replay_node: save the replay store at least this often (background); 0: by episodes and at shutdown"""
    batch_wait: float = 0.002
    """learner_node: wait up to this many seconds for the other slots' steps before a partial batch"""
    update_timeout: float = 10.0
    """learner_node: update without slots silent this long after being heard (s; a lost sim machine); 0: wait"""
    unheard_timeout: float = 60.0
    """learner_node: a slot never heard holds the update this long (s; 0: for ever); no step at all this long: warned"""
    resume: bool = False
    """replay_node, learner_node: continue from run_dir (the launcher sets it when it respawns them)"""
    train: bool = True
    """learner_node: false = inference only: drive the slots with run_dir's trained policy, write nothing"""
    respawn: bool = False
    """launcher: restart a node that dies"""
    respawn_delay: float = 1.0
    """launcher: seconds before a restart"""
    sim_processes: int = 1
    """launcher: split the slots over this many sim_node processes"""


@dataclass
class LogConfig:
    """What a run writes: checkpoints, TensorBoard, progress."""

    checkpoint_every: int = 10
    """save a checkpoint every this many updates (0: only at the end)"""
    snapshot_every: int = 0
    """keep the policy (and, in ppod train, D_R and D_V) every this many frames in run_dir/snapshots (0: never)"""
    tensorboard: bool = True
    """write TensorBoard scalars to run_dir/tb"""
    progress: bool = True
    """show a progress bar (ppod train)"""
    window: int = 100
    """live episodes in the moving success-rate and return averages"""


@dataclass
class Config:
    """One experiment: the task, the algorithm and every group above."""

    task: str = ""
    """name written into episode metadata; empty: env_id"""
    env_id: str = "ppod_ros/SparseLunarLander-v0"
    """gymnasium id of the task"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """keyword arguments for gymnasium.make"""
    num_envs: int = 8
    """env slots"""
    seed: int = 0
    """seed of every RNG (slot k's env gets seed * 1000 + k)"""
    algo: str = "ppod"
    """ppod | ppo | ppo_bc | bc | gail (see ppod_ros/core/registry.py)"""
    total_frames: int = 1_000_000
    """transitions to train on (live and replayed alike)"""
    run_dir: str = "runs/default"
    """where checkpoints, the replay store, TensorBoard and the summary go"""
    demo_dir: str = ""
    """folder of demonstration bags loaded into D_R"""
    torch_threads: int = 0
    """torch intra-op threads; 0: auto (1 for vector observations or a small machine)"""
    torch_update_threads: int = 0
    """torch intra-op threads during the PPO update; 0: auto (every core for camera tasks: the envs wait for it)"""
    env_processes: int = 0
    """ppod train: worker processes stepping the live envs (0: its own process); for the stack see ros.sim_processes"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    gail: GailConfig = field(default_factory=GailConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    ros: RosConfig = field(default_factory=RosConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


#: group name -> its dataclass (``ppo`` -> :class:`PPOConfig`, ...)
GROUPS: dict[str, type] = {
    f.name: f.default_factory  # type: ignore[misc]
    for f in dataclasses.fields(Config)
    if isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory)
}


# ---------------------------------------------------------------------------------------------
# field metadata: types and docstrings
# ---------------------------------------------------------------------------------------------
@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal under each field)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:]):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


@dataclass(frozen=True)
class Param:
    """One leaf of the configuration, as a ROS parameter: dotted name, type, default, description."""

    name: str
    type: Any
    default: Any
    doc: str


def parameters(cfg: Config | None = None) -> list[Param]:
    """Every leaf of the configuration in declaration order (``env_kwargs`` is one mapping leaf).
    With ``cfg`` the defaults are its values."""
    cfg = Config() if cfg is None else cfg
    out: list[Param] = []
    for f in dataclasses.fields(Config):
        value = getattr(cfg, f.name)
        if f.name in GROUPS:
            group_cls = GROUPS[f.name]
            docs = field_docs(group_cls)
            hints = _hints(group_cls)
            for g in dataclasses.fields(group_cls):
                out.append(Param(f"{f.name}.{g.name}", hints[g.name], getattr(value, g.name), docs.get(g.name, "")))
        else:
            out.append(Param(f.name, _hints(Config)[f.name], value, field_docs(Config).get(f.name, "")))
    return out


# ---------------------------------------------------------------------------------------------
# building a Config from mappings: one coercer for files, --set and ROS parameters
# ---------------------------------------------------------------------------------------------
def coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` as type ``tp`` (YAML 1.1 reads ``1e-5`` as a string; ROS gives arrays and ints
    where a float is meant); anything that does not fit is a :class:`ConfigError` naming ``where``."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
        if not f.is_integer():
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return int(f)
    if tp is str:
        if isinstance(value, (dict, list)):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return "" if value is None else str(value)
    origin = typing.get_origin(tp)
    if origin is list:
        if isinstance(value, str):
            value = yaml.safe_load(value)
        if not isinstance(value, (list, tuple)) and type(value).__name__ != "array":
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = typing.get_args(tp)
        return [coerce(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if isinstance(value, str):
            value = yaml.safe_load(value) if value.strip() else {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover - a new field type


def merge(obj: Any, data: dict, where: str, prefix: str = "") -> Any:
    """A copy of dataclass ``obj`` with ``data`` (a nested mapping) applied, strictly. Errors name
    the file or source (``where``) and the dotted key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: '{prefix.rstrip('.')}' must be a mapping, got {data!r}")
    cls: type = type(obj)
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    changes: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{where or 'config'}: unknown key '{name}' (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge(current, value if value is not None else {}, where, f"{name}.")
        elif key == "env_kwargs":
            changes[key] = {**current, **coerce(hints[key], value, _at(where, name))}
        else:
            changes[key] = coerce(hints[key], value, _at(where, name))
    return dataclasses.replace(obj, **changes)


def _at(where: str, name: str) -> str:
    return f"{where}: {name}" if where else name


def unflatten(flat: dict[str, Any]) -> dict[str, Any]:
    """``{'ppo.clip': 0.2}`` -> ``{'ppo': {'clip': 0.2}}``; ``env_kwargs.x`` keys join the mapping."""
    out: dict[str, Any] = {}
    for name, v in flat.items():
        parts = name.split(".")
        if parts[0] == "env_kwargs" and len(parts) > 1:
            parts = ["env_kwargs", ".".join(parts[1:])]
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


def flatten(cfg: Config) -> dict[str, Any]:
    """``{'ppo.clip': 0.2, ...}`` for every leaf (``env_kwargs`` stays one mapping)."""
    return {p.name: p.default for p in parameters(cfg)}


def from_dict(data: dict[str, Any], where: str = "") -> Config:
    """A validated :class:`Config` from a nested mapping (missing keys take their defaults)."""
    cfg = merge(Config(), data, where)
    return finalize(cfg)


def apply_overrides(cfg: Config, overrides: list[str] | dict[str, Any] | None, where: str = "override") -> Config:
    """Apply ``group.key=value`` strings (or a flat dotted mapping) to ``cfg``."""
    if not overrides:
        return cfg
    flat: dict[str, Any] = {}
    if isinstance(overrides, dict):
        flat = dict(overrides)
    else:
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override '{item}' must look like group.key=value")
            k, v = item.split("=", 1)
            flat[k.strip()] = yaml.safe_load(v)
    return finalize(merge(cfg, unflatten(flat), ""))


def finalize(cfg: Config) -> Config:
    """Validate ``cfg`` and fill the derived defaults (``task`` = ``env_id``)."""
    validate(cfg)
    return cfg if cfg.task else dataclasses.replace(cfg, task=cfg.env_id)


def validate(cfg: Config) -> None:
    r = cfg.replay
    if cfg.algo not in ALGORITHMS:
        raise ConfigError(f"algo must be one of {', '.join(ALGORITHMS)} (got '{cfg.algo}')")
    if not (0.0 <= r.rho <= 1.0 and 0.0 <= r.phi <= 1.0 and r.rho + r.phi <= 1.0 + 1e-12):
        raise ConfigError(f"replay.rho and replay.phi must lie in [0, 1] with rho + phi <= 1 (got {r.rho}, {r.phi})")
    if r.phi > 0 and r.dv_capacity <= 0:
        raise ConfigError("replay.phi > 0 needs replay.dv_capacity > 0")
    if r.priority_shift not in ("nonneg", "min"):
        raise ConfigError(f"replay.priority_shift must be 'nonneg' or 'min' (got '{r.priority_shift}')")
    if cfg.num_envs < 1:
        raise ConfigError("num_envs must be >= 1")
    if cfg.ppo.num_steps < 1 or cfg.ppo.num_minibatches < 1:
        raise ConfigError("ppo.num_steps and ppo.num_minibatches must be >= 1")
    if cfg.ros.sitting < 0 or cfg.ros.restarts < 0:
        raise ConfigError(f"ros.sitting and ros.restarts must be >= 0 (got {cfg.ros.sitting}, {cfg.ros.restarts})")
    if cfg.ros.mode not in ("lockstep", "realtime"):
        raise ConfigError(f"ros.mode must be 'lockstep' or 'realtime' (got '{cfg.ros.mode}')")
    if cfg.model.cnn_precision not in ("float32", "bfloat16"):
        raise ConfigError(f"model.cnn_precision must be 'float32' or 'bfloat16' (got '{cfg.model.cnn_precision}')")
    if cfg.gail.reward not in ("logit", "positive"):
        raise ConfigError(f"gail.reward must be 'logit' or 'positive' (got '{cfg.gail.reward}')")
    if cfg.model.kind not in ("", "mlp", "cnn_gru"):
        raise ConfigError(f"model.kind must be '', 'mlp' or 'cnn_gru' (got '{cfg.model.kind}')")


def effective_replay(cfg: Config) -> ReplayConfig:
    """The replay settings after the algorithm's own rule: one that never replays gets rho = phi = 0."""
    if ALGORITHMS[cfg.algo].replays:
        return cfg.replay
    return dataclasses.replace(cfg.replay, rho=0.0, phi=0.0)


def read_params_file(path: str | Path) -> dict[str, Any]:
    """The merged ``ros__parameters`` of a file: ``/**`` first, then every node section."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping of node sections")
    unknown = set(doc) - {"/**", *NODE_SECTIONS}
    if unknown:
        raise ConfigError(f"{path}: unknown sections {sorted(unknown)}")
    sections = []
    for section in ("/**",) + NODE_SECTIONS:
        if section not in doc:
            continue
        body = doc[section] or {}
        params = body.get("ros__parameters", {}) if isinstance(body, dict) else None
        if not isinstance(params, dict):
            raise ConfigError(f"{path}: section '{section}' needs a ros__parameters mapping")
        sections.append((section, params))
    return {"sections": sections}


def load_config(path: str | Path | None = None, overrides: list[str] | dict[str, Any] | None = None) -> Config:
    """Defaults, then the file's ``/**`` section, then every node section, then ``overrides``."""
    cfg = Config()
    if path is not None:
        for section, params in read_params_file(path)["sections"]:
            cfg = merge(cfg, params, f"{path}:{section}")
    return apply_overrides(finalize(cfg), overrides)


def params_document(cfg: Config) -> dict[str, Any]:
    """``cfg`` as a ``ros__parameters`` document (``/**`` only): the file the launcher hands to every
    node, and the record of a run's configuration. Empty mappings and lists are left out (a ROS
    parameter needs a value); their defaults are empty anyway."""

    def clean(d: dict) -> dict:
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                v = clean(v)
                if not v:
                    continue
            elif isinstance(v, (list, tuple)) and not v:
                continue
            out[k] = list(v) if isinstance(v, tuple) else v
        return out

    return {"/**": {"ros__parameters": clean(cfg.to_dict())}}


def write_params_file(cfg: Config, path: str | Path, header: str = "") -> Path:
    """Write :func:`params_document` to ``path`` atomically; ``load_config(path)`` reads it back."""
    from ppod_ros.io.files import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(f"# {line}\n" for line in header.splitlines())
    text += yaml.safe_dump(params_document(cfg), sort_keys=False, default_flow_style=None)
    return atomic_write(path, lambda f: f.write(text.encode()))


def to_json(cfg: Config) -> str:
    return json.dumps(cfg.to_dict(), indent=2, sort_keys=True)


# --- the command-line options shared by the commands that read a config ------------------------
def add_set_argument(ap, example: str = "ppo.lr=1e-4", what: str = "a parameter") -> None:
    """``--set GROUP.KEY=VALUE`` (repeatable, into ``args.overrides``): every command that reads a config."""
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="GROUP.KEY=VALUE",
        help=f"override {what}, e.g. --set {example} (repeatable)",
    )


def add_override_arguments(ap: argparse.ArgumentParser) -> None:
    """The ``--set``/``--frames``/``--run-dir`` options shared by ``ppod train`` and ``ppod launch``."""
    add_set_argument(ap)
    ap.add_argument("--frames", type=int, help="shortcut for --set total_frames=N")
    ap.add_argument("--run-dir", help="shortcut for --set run_dir=DIR")


def overrides_from_args(args: argparse.Namespace) -> list[str]:
    overrides = list(args.overrides)
    if args.frames is not None:
        overrides.append(f"total_frames={args.frames}")
    if args.run_dir:
        overrides.append(f"run_dir={args.run_dir}")
    return overrides
