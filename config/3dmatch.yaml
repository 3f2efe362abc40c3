# 3DMatch indoor fragments (the paper's 3-D setting): 5 cm voxels, no input features, RANSAC 10k
# with ICP after it, success at RTE < 0.3 m and RRE < 15 deg. The 2-D radar options (position prior,
# rival negatives, top-k matching) have no 3-D counterpart and are set back to the paper's.
voxel:
  dim: 3
  voxel_size: 0.05
  feature_fields: []            # constant ones
  feature_offset: []
  feature_scale: []
model:                          # FCGF's widths: the narrower default is measured on radar only
  encoder_channels: [32, 64, 128, 256]
  decoder_channels: [64, 64, 64, 128]
matching:
  top_k: 1
ransac:
  iterations: 10000
  refine_thresholds: [1.0]
  prior_sigma_m: 0.0            # 2-D only
icp:
  enabled: true
  max_correspondence_distance: 0.07
train:
  batch_size: 4                 # 3-D fragments hold ~20k voxels
  lr: 0.1                       # FCGF's
  label_max_cycle_m: 0.0
  label_max_cycle_deg: 0.0
  label_pool: 1
  rival_negatives: false        # 2-D only
  rival_weight: 1.0
eval:
  rte_threshold: 0.3
  rre_threshold_deg: 15.0
  fmr_inlier_distance: 0.1
data:
  source: threedmatch
