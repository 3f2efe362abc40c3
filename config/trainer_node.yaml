# Defaults of trainer_node; they mirror direg_ros/params.py (TrainerNodeParams), and a test checks that
# they agree. Descriptions: `ros2 run direg_ros trainer_node --help`.
trainer_node:
  ros__parameters:
    mode: "offline"
    bags: []
    config: ""
    overrides: []
    out_dir: "runs/trainer_node"
    device: "cpu"
    checkpoint_every_steps: 200
    max_steps: 0
    resume: true
    nproc: 1
    max_restarts: 0
    points_topic: "/radar/points"
    coarse_topic: "/gnss/odom"
    buffer_size: 2000
    min_pairs: 16
    live_gaps: [1, 3]
    keep_checkpoints: 3
    qos_reliability: "sensor_data"
    qos_depth: 10
    diagnostics_period_s: 1.0
