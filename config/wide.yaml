# The radar defaults with FCGF's ResUNet widths (the defaults until 2026-12-20): 128 and 256
# channels at strides 4 and 8, decoder 64-64-64-128. 299 instead of 115 MFLOP per radar pair, for
# the same accuracy after 4,000 steps (docs/RESULTS.md, 2026-12-20: a narrower network on the same
# budget); kept to reproduce figures measured with it.
model:
  encoder_channels: [32, 64, 128, 256]
  decoder_channels: [64, 64, 64, 128]
