# An experiment towards a 25 MB model (docs/results/bench/compact.md, "A denoiser trained with the
# compact database"): the plain-CNN encoder with a last stage of 128 channels, so that its feature is
# 128-d and the database's keys need no projection, and the database thinned to one entry per pose
# cell of 1.75 m x 10° (about 78 k entries, 10 MB of int8 keys). Measured 2026-12-21 (compact.md,
# "Two more ways to 128-d keys"): after this one cycle the model alone gives 39.1 % on the test drives
# against the shipped model's 69.2 %, and the line is not continued. The shipped model's first command
# otherwise (train_small_cnn.yaml). One resumable command, about 2 hours of one core, from a folder
# that holds data/synth:
#   train --config config/train_small_cnn128.yaml
base: train_small_cnn.yaml
out_dir: runs/small_cnn128
model:
  cnn_widths: [32, 64, 128, 128]
database:
  thin_cell: 1.75
  thin_yaw: 10.0
