# Indoor RGB-D fragments (3DMatch): 5 cm voxels, constant input features, RANSAC 10k + ICP.
voxel:
  dim: 3
  voxel_size: 0.05
  feature_fields: []
  feature_offset: []
  feature_scale: []
ransac:
  iterations: 10000
  inlier_threshold_voxels: 2.0
  edge_length_ratio: 0.8
icp:
  enabled: true
  max_correspondence_distance: 0.07
train:
  batch_size: 4
  augment:
    max_rotation_deg: 360.0
eval:
  rte_threshold: 0.3
  rre_threshold_deg: 15.0
  fmr_inlier_distance: 0.1
  fmr_inlier_ratio: 0.05
data:
  source: threedmatch
