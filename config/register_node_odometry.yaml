# register_node as radar odometry: each scan against the one before, the GNSS fix as the initial
# guess. Used by the README, `direg demo` (tracks figure), `direg demo --ros` and the end-to-end test:
#   ros2 run direg_ros register_node --ros-args --params-file config/register_node_odometry.yaml \
#     -p checkpoint:=MODEL -r points:=/radar/points -r initial_guess:=/gnss/odom
# Everything not named here: config/register_node.yaml and the checkpoint's config.
register_node:
  ros__parameters:
    use_initial_guess: true
    keyframe_distance_m: 0.0            # a keyframe every scan: each pose is relative to the last
    keyframe_angle_deg: 0.0
    keyframe_reset_after_failures: 1
    ransac:
      # Over one scan interval the GNSS's relative error is ~0.4 m / 0.5 deg: a bounded search
      # cannot slide along a guardrail.
      max_correction_m: 2.0
      max_correction_deg: 3.0
    icp:
      enabled: true                     # closes RANSAC's near misses
      max_correspondence_distance: 1.0  # tau_1 at 0.5 m voxels
    registrar:
      # In the bounded search the inlier ratio no longer tells right from wrong poses (200
      # consecutive test pairs: a 0.05 floor refused 55 right poses and no wrong one).
      min_inlier_ratio: 0.0
      min_inliers: 5
