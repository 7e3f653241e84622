"""ROS 2 package ``birotor_recorder``: thin executables around the ``birotor`` distribution's nodes."""
