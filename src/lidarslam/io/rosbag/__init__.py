"""ROS bags, ROS1 (``.bag``) and ROS2 (a folder with ``metadata.yaml``, ``.db3``, ``.mcap``), through ``rosbags``.

:mod:`~lidarslam.io.rosbag.scans` reads and writes 2D ``sensor_msgs/LaserScan`` logs;
:mod:`~lidarslam.io.rosbag.depth` reads depth cameras (``sensor_msgs/Image`` and its compressed transports,
decoded by :mod:`~lidarslam.io.rosbag.depth_image`; IMU and reference poses by :mod:`~lidarslam.io.rosbag.motion`)
and :mod:`~lidarslam.io.rosbag.depth_writer` writes them. :mod:`~lidarslam.io.rosbag.records` walks a ROS1 bag
whose index rosbags refuses; :mod:`~lidarslam.io.rosbag.bags` and :mod:`~lidarslam.io.rosbag.topics` hold what
the others share.
"""
