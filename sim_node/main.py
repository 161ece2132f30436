"""Console entry point: ``sim_node [--ros-args ...]``."""

from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    from ppod_ros.ros.environment import run_node

    def factory():
        from .node import SimNode

        return SimNode()

    return run_node(factory, args, name="sim_node")


if __name__ == "__main__":
    sys.exit(main())
