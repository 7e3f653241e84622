"""``ros2 run birotor_control cmd_mux``: the command mux (forwards one controller's commands).

The node itself lives in the ``birotor`` Python distribution (``controller_nodes.mux``); this package
only installs it where ``ros2 run`` looks (``lib/birotor_control/cmd_mux``).
"""

from __future__ import annotations

import sys

MODULE = "controller_nodes.mux"


def main(args: list[str] | None = None) -> int:
    """Run ``controller_nodes.mux.main``; a missing ``birotor`` distribution is a one-line error, not a traceback."""
    try:
        from controller_nodes.mux import main as node_main
    except ImportError as exc:
        print(f"birotor_control/cmd_mux: cannot import {MODULE} ({exc}); install the birotor distribution into "
              "the Python that runs ROS 2 (see ros_pkgs/README.md)", file=sys.stderr)
        return 1
    return int(node_main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
