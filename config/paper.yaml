# The paper's radar setting (DiReg, BMVC 2024): what the built-in defaults (the product's radar
# setting, direg_core/config.py) change, set back. Tables that reproduce the paper name this preset:
# `direg train --config paper`. Why the defaults depart from it: docs/DEPARTURES.md.
model:
  encoder_channels: [32, 64, 128, 256]   # FCGF's ResUNetBN2C widths
  decoder_channels: [64, 64, 64, 128]
matching:
  top_k: 1                      # nearest neighbour only
registrar:
  source_frame: prior           # the network sees the source after the prior
ransac:
  refine_thresholds: [1.0]      # one refit at tau_1
  prior_sigma_m: 0.0            # RANSAC scores inliers alone
train:
  lr: 0.1                       # FCGF's learning rate
  label_max_cycle_m: 0.0        # every pseudo-label is used
  label_max_cycle_deg: 0.0
  label_pool: 1
  rival_negatives: false        # FCGF's hardest-contrastive loss alone
  rival_weight: 1.0
  overlap_teacher: false        # label, then train, in one process
