"""The simulator (and the recorder) alone, for a controller started elsewhere (e.g. on another machine).

    ros2 launch birotor_bringup sim.launch.py [tail:=true] [mode:=realtime] [record:=false]

The simulator waits for one controller publishing on cmd/* (controller.launch.py).

The nodes and their parameters are described in :mod:`birotor_bringup.graph` (function sim_graph).
"""

from birotor_bringup.graph import launch_description


def generate_launch_description():
    return launch_description("sim")
