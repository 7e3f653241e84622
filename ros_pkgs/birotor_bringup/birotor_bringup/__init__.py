"""ROS 2 package ``birotor_bringup``: launch files, parameter files and the graph they describe (:mod:`.graph`)."""
