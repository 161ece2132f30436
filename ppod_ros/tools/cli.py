"""The ``ppod`` command. Each subcommand lives in its own module and parses its own arguments."""

from __future__ import annotations

import importlib
import os
import sys

# subcommand -> (module:function, one-line help). Imports are lazy so `ppod --help` is instant.
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("ppod_ros.trainer:main", "train in one process (no ROS) from a config file"),
    "eval": ("ppod_ros.tools.evaluate:main", "evaluate a trained policy on unseen seeds, in one process"),
    "launch": ("ppod_ros.tools.launch:main", "start the whole ROS 2 stack for a config file"),
    "topic": ("ppod_ros.tools.topic_tools:topic_main", "list | info | echo | hz, like `ros2 topic`"),
    "node": ("ppod_ros.tools.topic_tools:node_main", "list running nodes, like `ros2 node list`"),
    "demos": ("ppod_ros.tools.demos:main", "make, inspect and check demonstration bags"),
    "buffers": ("ppod_ros.tools.buffers:main", "list and draw what a run's D_R and D_V hold"),
    "arena": ("ppod_ros.envs.arena_tools:main", "render arena overviews, demo strips, trajectories"),
    "view": ("ppod_ros.tools.view.app:main", "watch and drive a running stack in a browser"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    rows = "\n".join(f"  {c:<{width}}  {h}" for c, (_, h) in COMMANDS.items())
    return f"usage: ppod <command> [args...]\n\ncommands:\n{rows}\n\n`ppod <command> --help` for details."


# libgomp's idle threads spin 300,000 times before they sleep. In a training loop that also steps
# envs and runs numpy between torch calls, the spinning thread takes a core from them (an update of
# one_box_easy: 45.7 s with the default, 43.5 s with 1,000; docs/arenas.md, "Training throughput").
# Set here, before anything loads torch; children (the launcher's nodes) inherit it; a user's own
# value wins.
OMP_DEFAULTS = {"GOMP_SPINCOUNT": "1000"}


def main(argv: list[str] | None = None) -> int:
    for key, value in OMP_DEFAULTS.items():
        os.environ.setdefault(key, value)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        print(f"ppod: unknown command '{cmd}'\n\n{_usage()}", file=sys.stderr)
        return 2
    target, _ = COMMANDS[cmd]
    mod_name, func_name = target.split(":")
    func = getattr(importlib.import_module(mod_name), func_name)
    return int(func(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
