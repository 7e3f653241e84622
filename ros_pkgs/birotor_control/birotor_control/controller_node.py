"""``ros2 run birotor_control controller_node``: one controller node (takes the state, publishes commands).

The node itself lives in the ``birotor`` Python distribution (``controller_nodes.node``); this package
only installs it where ``ros2 run`` looks (``lib/birotor_control/controller_node``).
"""

from __future__ import annotations

import sys

MODULE = "controller_nodes.node"


def main(args: list[str] | None = None) -> int:
    """Run ``controller_nodes.node.main``; a missing ``birotor`` distribution is a one-line error, not a traceback."""
    try:
        from controller_nodes.node import main as node_main
    except ImportError as exc:
        print(f"birotor_control/controller_node: cannot import {MODULE} ({exc}); install the birotor distribution into "
              "the Python that runs ROS 2 (see ros_pkgs/README.md)", file=sys.stderr)
        return 1
    return int(node_main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
