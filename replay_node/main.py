"""Console entry point: ``replay_node [--ros-args ...]``."""

from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    from ppod_ros.ros.environment import run_node

    def factory():
        from .node import ReplayNode

        return ReplayNode()

    return run_node(factory, args, name="replay_node")


if __name__ == "__main__":
    sys.exit(main())
