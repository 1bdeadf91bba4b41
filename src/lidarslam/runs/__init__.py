"""Run folders: what a run writes, whole or not at all (:mod:`lidarslam.runs.folder`), for 2D SLAM
(:mod:`lidarslam.runs.slam2d`) and 3D mapping (:mod:`lidarslam.runs.map3d`)."""
