"""``birotor node sim|controller|mux|recorder [--ros-args ...]``: run one ROS 2 node in this process.

The same entry points as the ament packages' executables (``sim_node.node:main``,
``controller_nodes.node:main``, ``controller_nodes.mux:main``, ``runlog.recorder_node:main``);
everything after the node's name goes to rclpy (``--ros-args -p mode:=realtime``,
``--params-file FILE.yaml``, ``-r __ns:=/other``). ``ping`` and ``pong`` are the two ends of
``birotor bench loop``'s DDS round-trip measurement.
"""

from __future__ import annotations

import argparse
import importlib

HELP = "run one ROS node (sim, controller, mux, recorder) in this process"

NODES: dict[str, tuple[str, str]] = {
    "sim": ("sim_node.node", "main"),
    "controller": ("controller_nodes.node", "main"),
    "mux": ("controller_nodes.mux", "main"),
    "recorder": ("runlog.recorder_node", "main"),
    "ping": ("birotor.bench_loop", "ping_main"),
    "pong": ("birotor.bench_loop", "pong_main"),
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("which", choices=list(NODES), help="the node to run")
    parser.add_argument("ros_args", nargs=argparse.REMAINDER,
                        help="arguments for rclpy, starting with --ros-args")


def run(args: argparse.Namespace) -> int:
    module_name, function = NODES[args.which]
    main = getattr(importlib.import_module(module_name), function)
    return int(main([f"birotor-node-{args.which}", *args.ros_args]) or 0)
