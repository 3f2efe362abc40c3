# Defaults of register_node; they mirror direg_ros/params.py (RegisterNodeParams), and a test checks that
# they agree. Descriptions: `ros2 run direg_ros register_node --help`. The registration settings
# (ransac.*, registrar.*, icp.*, matching.top_k) are the checkpoint's unless set here or with -p,
# by the config's own names; config/register_node_odometry.yaml is such a set.
register_node:
  ros__parameters:
    checkpoint: ""
    device: "cpu"
    pairing: "consecutive"
    keyframe_distance_m: 2.0
    keyframe_angle_deg: 10.0
    keyframe_reset_after_failures: 3
    sync_slop_s: 0.05
    sync_queue_size: 10
    use_initial_guess: false
    initial_guess_max_gap_s: 0.5
    initial_guess_wait_s: 0.2
    num_threads: 1
    qos_reliability: "sensor_data"
    qos_depth: 5
    sensor_frame: ""
    odom_frame: "odom"
    base_frame: "base_link"
    base_from_sensor: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    publish_tf: true
    diagnostics_period_s: 1.0
    log_throttle_s: 5.0
