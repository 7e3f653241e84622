"""Run files: one MCAP file per run, rosbag2-compatible, readable without ROS.

* :mod:`runlog.schemas` - full ``ros2msg`` definitions as rosbag2 writes them;
* :mod:`runlog.writer` - :class:`~runlog.writer.RunWriter` (crash-safe chunking, metadata records);
* :mod:`runlog.metadata` - the ``birotor_run`` description (:func:`~runlog.metadata.run_metadata`);
* :mod:`runlog.rollout` - write an in-process trajectory (the only rclpy user here, lazily);
* :mod:`runlog.reader` - :func:`~runlog.reader.read_run`, tolerant of truncated files;
* :mod:`runlog.metrics` - settling times, steady-state error, total reward, :func:`~runlog.metrics.evaluate`;
* :mod:`runlog.recover` - rewrite a truncated file as a complete one;
* :mod:`runlog.plots` - per-run PNG figures;
* ``runlog.recorder_node`` - the ROS 2 recorder (a thin adapter over :class:`RunWriter`).
"""
