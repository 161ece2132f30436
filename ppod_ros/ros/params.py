"""The typed configuration as ROS 2 parameters.

Every field of :class:`ppod_ros.core.config.Config` is declared on every node with
``declare_parameter(name, value, ParameterDescriptor(description, type, read_only))``, so
``ros2 param list`` / ``ros2 param describe`` show each one with its type and its one-line
docstring. They are read-only: a node reads its configuration once, at start.

Values come from the node's command line, as for any ROS node: ``--ros-args --params-file FILE``
(the sections ``/**`` and the node's own name apply, the node's winning) and ``-p name:=value``
(which win over files). They are read here with the project's own strict reader, so that one
coercer (:func:`ppod_ros.core.config.coerce`) serves files, ``--set`` and ROS alike, a typo is an
error naming the parameter instead of a silently ignored override, and ``-p ppo.lr:=1`` is the
float it means. ``env_kwargs`` is a mapping: a nested mapping in a file, or a YAML string
``-p env_kwargs:="{max_steps: 50}"``; it is declared as that YAML string.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import ParameterDescriptor, ParameterType

from ppod_ros.core.config import Config, ConfigError, Param, finalize, merge, parameters, unflatten

#: parameters rclpy itself declares on every node
BUILTIN = ("use_sim_time", "start_type_description_service")

_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}


def ros_type(p: Param) -> int:
    if p.type in _TYPES:
        return _TYPES[p.type]
    if getattr(p.type, "__origin__", None) is list:
        (item,) = p.type.__args__
        return ParameterType.PARAMETER_DOUBLE_ARRAY if item is float else ParameterType.PARAMETER_INTEGER_ARRAY
    return ParameterType.PARAMETER_STRING  # env_kwargs: a YAML mapping as text


def ros_value(p: Param, value: Any) -> Any:
    return json.dumps(value) if ros_type(p) == ParameterType.PARAMETER_STRING and not isinstance(value, str) else value


# --- reading the command line -------------------------------------------------------------------
def ros_arguments(args: list[str]) -> list[str]:
    """The tokens inside ``--ros-args ... [--]`` sections."""
    out: list[str] = []
    inside = False
    for a in args:
        if a == "--ros-args":
            inside = True
        elif a == "--" and inside:
            inside = False
        elif inside:
            out.append(a)
    return out


def _sections_for(node_name: str, fqn: str) -> tuple[str, ...]:
    return ("/**", node_name, fqn, fqn.lstrip("/"), f"/**/{node_name}")


def overrides_from_args(args: list[str], node_name: str, fqn: str) -> dict[str, Any]:
    """The nested parameter mapping for node ``fqn`` from ``--params-file`` files and ``-p`` values,
    in command-line order (later wins, ``-p`` after files)."""
    tokens = ros_arguments(args)
    files: list[str] = []
    singles: list[str] = []
    i = 0
    while i < len(tokens):
        t = tokens[i]
        if t == "--params-file" and i + 1 < len(tokens):
            files.append(tokens[i + 1])
            i += 2
            continue
        if t in ("-p", "--param") and i + 1 < len(tokens):
            singles.append(tokens[i + 1])
            i += 2
            continue
        i += 1
    merged: dict[str, Any] = {}
    for f in files:
        try:
            doc = yaml.safe_load(Path(f).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"--params-file {f}: {exc}") from None
        if not isinstance(doc, dict):
            raise ConfigError(f"--params-file {f}: expected a mapping of node sections")
        for section in _sections_for(node_name, fqn):
            body = doc.get(section)
            if body is None:
                continue
            params = body.get("ros__parameters") if isinstance(body, dict) else None
            if not isinstance(params, dict):
                raise ConfigError(f"--params-file {f}: section '{section}' needs a ros__parameters mapping")
            _deep_merge(merged, params)
    for item in singles:
        if ":=" not in item:
            raise ConfigError(f"-p {item}: expected name:=value")
        name, text = item.split(":=", 1)
        if name.split(".")[0] in BUILTIN or name.startswith("qos_overrides."):
            continue
        _deep_merge(merged, unflatten({name: yaml.safe_load(text) if text else ""}))
    for name in BUILTIN:
        merged.pop(name, None)
    merged.pop("qos_overrides", None)
    return merged


def _deep_merge(base: dict, extra: dict) -> None:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict) and k != "env_kwargs":
            _deep_merge(base[k], v)
        elif isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k] = {**base[k], **v}
        else:
            base[k] = v


# --- declaring ----------------------------------------------------------------------------------
def declare_config(node, args: list[str] | None = None) -> Config:
    """Read the node's configuration from its command line (``args``, default ``sys.argv``),
    declare every field as a typed, described, read-only parameter and return the :class:`Config`.
    A :class:`ConfigError` names an unknown or ill-typed parameter."""
    args = list(sys.argv if args is None else args)
    data = overrides_from_args(args, node.get_name(), node.get_fully_qualified_name())
    cfg = finalize(merge(Config(), data, ""))
    for p in parameters(cfg):
        descriptor = ParameterDescriptor(name=p.name, type=ros_type(p), description=p.doc, read_only=True)
        node.declare_parameter(p.name, ros_value(p, p.default), descriptor, ignore_override=True)
    return cfg


def parameters_markdown() -> str:
    """The parameter table of docs/ros.md, from the dataclasses: name, ROS type, default, description
    (``|`` and ``<`` escaped so that the Markdown table stays a table)."""

    def cell(text: str, code: bool = False) -> str:
        text = text.replace("|", "\\|")
        return text if code else text.replace("<", "&lt;").replace(">", "&gt;")

    def fmt(v: Any) -> str:
        return f"`{json.dumps(v)}`" if not isinstance(v, str) else (f"`'{v}'`" if v else "`''`")

    lines = ["| parameter | type | default | meaning |", "|---|---|---|---|"]
    for p in parameters():
        kind = _TYPE_NAMES[ros_type(p)] + (" (YAML mapping)" if p.name == "env_kwargs" else "")
        lines.append(f"| `{p.name}` | {kind} | {cell(fmt(p.default), code=True)} | {cell(p.doc)} |")
    return "\n".join(lines)


_TYPE_NAMES = {
    ParameterType.PARAMETER_BOOL: "bool",
    ParameterType.PARAMETER_INTEGER: "integer",
    ParameterType.PARAMETER_DOUBLE: "double",
    ParameterType.PARAMETER_STRING: "string",
    ParameterType.PARAMETER_INTEGER_ARRAY: "integer[]",
    ParameterType.PARAMETER_DOUBLE_ARRAY: "double[]",
}
