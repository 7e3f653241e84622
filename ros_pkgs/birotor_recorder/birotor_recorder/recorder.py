"""``ros2 run birotor_recorder recorder``: the recorder (the run's topics and metadata into an MCAP file).

The node itself lives in the ``birotor`` Python distribution (``runlog.recorder_node``); this package
only installs it where ``ros2 run`` looks (``lib/birotor_recorder/recorder``).
"""

from __future__ import annotations

import sys

MODULE = "runlog.recorder_node"


def main(args: list[str] | None = None) -> int:
    """Run ``runlog.recorder_node.main``; a missing ``birotor`` distribution is a one-line error, not a traceback."""
    try:
        from runlog.recorder_node import main as node_main
    except ImportError as exc:
        print(f"birotor_recorder/recorder: cannot import {MODULE} ({exc}); install the birotor distribution into "
              "the Python that runs ROS 2 (see ros_pkgs/README.md)", file=sys.stderr)
        return 1
    return int(node_main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
