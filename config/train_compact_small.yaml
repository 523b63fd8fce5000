# The shipped model with a compact feature database (docs/results/bench/compact.md): the shipped
# encoder as it is (encoder.steps 0), its database thinned to one entry per pose cell of 1.75 m x 10°
# and projected onto 128 principal axes, and a denoiser trained with that database, so that its
# retrieval guidance sees at training what it sees at inference. One resumable command, 38 minutes
# of one core (view bank, feature cache, augmented encodings, 1,000 denoiser steps), from a folder
# that holds data/synth:
#   train --config config/train_compact_small.yaml
#   compact_checkpoint runs/compact/model.pt runs/compact/model16.pt --cell 0 --dims 0   # 21.8 MB
# Measured and not shipped: the model alone gains 0.1-0.2 points over compact_checkpoint alone, still
# 3.4-3.5 below the full database (docs/results/bench/compact.md).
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
