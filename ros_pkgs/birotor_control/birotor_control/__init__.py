"""ROS 2 package ``birotor_control``: thin executables around the ``birotor`` distribution's nodes."""
