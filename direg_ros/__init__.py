"""direg_ros: ROS 2 nodes around direg_core."""
