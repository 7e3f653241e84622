"""ROS 2 package ``birotor_sim``: thin executables around the ``birotor`` distribution's nodes."""
