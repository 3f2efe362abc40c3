# Oxford Radar RobotCar (tiny: 11 real Navtech scans, ../shared/data/oxford_radar_robotcar_tiny):
# the radar setting of config/radar.yaml, with the input channel fitted to this sensor.
# Options not named here take the defaults in direg_core/config.py.
#
# Feature: the loader (direg_core/io/datasets/oxford.py) puts the Navtech 8-bit return power in the
# 'rcs' channel. Its range in the derived clouds is 60..136 (60 is the extraction's floor), mean 96,
# std 14.5 over the 11 scans, so (power - 96) / 15 is about a z-score in [-2.4, 2.7] (the radar
# default rcs / 10 would feed values of 6..14 into a BatchNorm-free first convolution).
#
# Prior: there is no GNSS in this data set; pairs are consecutive scans 2-6 m apart (gaps 1..3),
# registered from identity (oxford_pairs sets T_prior = I), so the teacher's bootstrap relies on
# the network alone, not on a coarse pose.
voxel:
  dim: 2
  voxel_size: 0.5
  feature_fields: [rcs]
  feature_offset: [96.0]
  feature_scale: [15.0]
ransac:
  iterations: 5000
  inlier_threshold_voxels: 2.0
icp:
  enabled: false
train:
  mode: direg
  batch_size: 8
  lr: 0.1
  momentum: 0.8
  weight_decay: 1.0e-4
  lr_decay: 0.99
  val_pairs: 0          # all pairs (27): unsupervised FMR / inlier ratio, never T_gt
eval:
  rte_threshold: 0.5
  rre_threshold_deg: 1.0
  fmr_inlier_distance: 1.0
  fmr_inlier_ratio: 0.05
data:
  source: oxford
  paths: [../shared/data/oxford_radar_robotcar_tiny]
