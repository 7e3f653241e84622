"""``ros2 run birotor_sim sim_node``: the simulator node (publishes /clock and the state, takes the commands).

The node itself lives in the ``birotor`` Python distribution (``sim_node.node``); this package
only installs it where ``ros2 run`` looks (``lib/birotor_sim/sim_node``).
"""

from __future__ import annotations

import sys

MODULE = "sim_node.node"


def main(args: list[str] | None = None) -> int:
    """Run ``sim_node.node.main``; a missing ``birotor`` distribution is a one-line error, not a traceback."""
    try:
        from sim_node.node import main as node_main
    except ImportError as exc:
        print(f"birotor_sim/sim_node: cannot import {MODULE} ({exc}); install the birotor distribution into "
              "the Python that runs ROS 2 (see ros_pkgs/README.md)", file=sys.stderr)
        return 1
    return int(node_main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
