"""``birotor node sim|controller|mux|recorder [--ros-args ...]``: run one ROS 2 node in this process.

The same entry points as the ament packages' executables (``sim_node.node:main``,
``controller_nodes.node:main``, ``controller_nodes.mux:main``, ``runlog.recorder_node:main``);
everything after the node's name goes to rclpy (``--ros-args -p mode:=realtime``,
``--params-file FILE.yaml``, ``-r __ns:=/other``). ``ping`` and ``pong`` are the two ends of
``birotor bench loop``'s DDS round-trip measurement. ``birotor node NAME --help`` (or ``-h``,
before any ``--ros-args``) prints the node's usage and parameters with their defaults
(:func:`birotor.ros_util.node_usage`) without starting ROS.
"""

from __future__ import annotations

import argparse
import importlib
import sys

NODES: dict[str, tuple[str, str]] = {
    "sim": ("sim_node.node", "main"),
    "controller": ("controller_nodes.node", "main"),
    "mux": ("controller_nodes.mux", "main"),
    "recorder": ("runlog.recorder_node", "main"),
    "ping": ("birotor.bench_loop", "ping_main"),
    "pong": ("birotor.bench_loop", "pong_main"),
}

# ping and pong have no module of their own (birotor.bench_loop): their usage is this.
PINGPONG_USAGE = """usage: birotor node {which} [-h] [--ros-args [-p count:=N] ...]

One end of `birotor bench loop`'s DDS round-trip measurement (node bench_{which}, namespace /birotor):
ping publishes bench/ping and waits for each answer on bench/pong, which pong echoes; ping prints
the round trips as one JSON object.

parameters (-p NAME:=VALUE), with their defaults:
  count 5000    (ping: the round trips measured, after 200 of warm-up)
"""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("which", choices=list(NODES), help="the node to run")
    parser.add_argument("ros_args", nargs=argparse.REMAINDER,
                        help="arguments for rclpy, starting with --ros-args; -h/--help before them: the "
                             "node's parameters")


def run(args: argparse.Namespace) -> int:
    from birotor.ros_util import wants_help

    module_name, function = NODES[args.which]
    # argv[0] is the program's name for rclpy, and for node_main's --help the usage line's.
    argv = [f"birotor node {args.which}", *args.ros_args]
    if args.which in ("ping", "pong") and wants_help(argv):  # no node module of their own (node_main does the rest)
        sys.stdout.write(PINGPONG_USAGE.format(which=args.which))
        return 0
    main = getattr(importlib.import_module(module_name), function)
    return int(main(argv) or 0)
