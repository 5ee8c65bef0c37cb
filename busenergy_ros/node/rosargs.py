"""ROS command-line arguments without rclpy: what the node and the tools need of them."""
from __future__ import annotations

from collections.abc import Sequence


def strip_ros_args(argv: Sequence[str]) -> list[str]:
    """Drop every ``--ros-args ... [--]`` block (as ``ros2 run`` may append one)."""
    out: list[str] = []
    inside = False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
            continue
        if inside and arg == '--':
            inside = False
            continue
        if not inside:
            out.append(arg)
    return out
