"""One controller publishing straight on cmd/* (no mux), e.g. on another machine than the simulator.

    ros2 launch birotor_bringup controller.launch.py [controllers:=pd|policy] [tail:=true] [gains_file:=G.yaml]
        [policy_file:=P.npz] [goal:="[0.0, 0.0]"] [mode:=lockstep|realtime] [namespace:=/birotor]

It declares only the arguments the controller uses (no start, duration, record, out, seed,
robot_state_publisher: those are the simulator's, sim.launch.py); any other is refused, named.

The nodes and their parameters are described in :mod:`birotor_bringup.graph` (function controller_graph).
"""

from birotor_bringup.graph import launch_description


def generate_launch_description():
    return launch_description("controller")
