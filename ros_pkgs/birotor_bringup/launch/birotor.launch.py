"""The whole bi-rotor graph, as `birotor fly` starts it: simulator, controller(s), command mux, recorder.

    ros2 launch birotor_bringup birotor.launch.py [tail:=true] [controllers:=pd,policy policy_file:=P.npz]
        [start:="[2.0, 0.0]"] [duration:=4.0] [mode:=lockstep|realtime] [record:=true out:=run.mcap]

`ros2 launch birotor_bringup birotor.launch.py --show-args` lists every argument.

The nodes and their parameters are described in :mod:`birotor_bringup.graph` (function full_graph).
"""

from birotor_bringup.graph import launch_description


def generate_launch_description():
    return launch_description("full")
