# The shipped model with a compact feature database (docs/results/bench/compact.md): the shipped
# encoder as it is (encoder.steps 0), its database thinned to one entry per pose cell of 1.75 m x 10°
# and projected onto 128 principal axes, and a denoiser trained with that database, so that its
# retrieval guidance sees at training what it sees at inference. One resumable command, about
# 40 minutes of one core (view bank, feature cache, augmented encodings, 1,000 denoiser steps):
#   train --config config/train_compact_small.yaml
# Everything else comes from train_small_cnn_long2.yaml (the shipped model's last command).
base: train_small_cnn_long2.yaml
out_dir: runs/compact
encoder:
  init_state: shipped
  steps: 0
database:
  thin_cell: 1.75
  thin_yaw: 10.0
  dims: 128
