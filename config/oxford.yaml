# Oxford Radar RobotCar (polar scans turned to points, RCS from the returned power): the radar
# defaults with the power channel's own normalisation. Data: ../shared/data/oxford_radar_robotcar_tiny.
voxel:
  feature_fields: [rcs]
  feature_offset: [96.0]        # the scans' power in dB sits near 96 with a spread of ~15
  feature_scale: [15.0]
train:
  val_pairs: 0                  # all pairs (27): unsupervised FMR / inlier ratio, never T_gt
data:
  source: oxford
  paths: [../shared/data/oxford_radar_robotcar_tiny]
