# Planar automotive radar (the simulator's default world, Oxford Radar RobotCar): the paper's radar
# setting. Options not named here take the defaults in direg_core/config.py.
voxel:
  dim: 2
  voxel_size: 0.5
  feature_fields: [rcs]
  feature_offset: [0.0]
  feature_scale: [10.0]
ransac:
  iterations: 5000
  inlier_threshold_voxels: 2.0
icp:
  enabled: false
train:
  mode: direg
  batch_size: 8
  # FCGF's 0.1 is for 3DMatch. Radar batches hold ~1,500 voxels; 10 min of direg each (1.3-1.7k
  # steps), picked by the unsupervised val FMR (no GT): lr 0.03 4.2 %, 0.1 16.7 %, 0.3 25.0 %,
  # 0.6 25.0 %, 1.0 22.9 %; of the tied two the one nearer FCGF's value.
  lr: 0.3
  momentum: 0.8
  weight_decay: 1.0e-4
  lr_decay: 0.99
eval:
  rte_threshold: 0.5
  rre_threshold_deg: 1.0
  fmr_inlier_distance: 1.0
  fmr_inlier_ratio: 0.05
