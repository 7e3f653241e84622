"""Control laws behind the :class:`~controller_nodes.base.Controller` protocol, and their ROS nodes."""
