# The radar defaults with a narrower coarse half of the ResUNet (stride 4 and 8: 64 and 128
# channels instead of 128 and 256; decoder 64 wide throughout). It does 115 instead of 299 MFLOP
# per radar pair: a 1.4x faster pair forward on one core and a 1.6x faster training step on 2
# cores. After 4,000 steps it scored 85.0 / 84.4 % RR (table / held-out) against the default
# widths' 84.0 / 83.6 % (docs/RESULTS.md, 2026-12-20: a narrower network on the same budget).
model:
  encoder_channels: [32, 64, 64, 128]
  decoder_channels: [64, 64, 64, 64]
