"""Data in and out of direg, one module per format.

``pointcloud2`` (sensor_msgs/PointCloud2 -> numpy / Scan, rclpy and rosbags messages),
``pointcloud2_encode`` (numpy / Scan -> PointCloud2),
``bags`` (read / write ROS bags with rosbags), ``pairs`` (pair mining and the geographic split),
``files`` (.npy / .pcd / .ply clouds, pairs CSV, matrix text), ``cloud_formats`` (the PCD and PLY
readers and writers behind ``files``), ``datasets/`` (real-data loaders).
Import from the modules; this package imports nothing so that ``direg_core.io.files`` does not pull
in rosbags.
"""
