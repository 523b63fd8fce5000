# The staged recipe for a short real recording (one drive of a few hundred metres, ~100 key frames):
#   train --config config/train_real.yaml --train-bags BAG... --out DIR
#   build_map BAG... --out DIR/model --checkpoint DIR/model.pt
# Nothing else is needed: the caches go under DIR/cache. Chosen on a split of kitti00_a's even key
# frames (every 4th trains, the ones between validate); see docs/results/kitti00/report.md.
# Differences from config/train_small_cnn.yaml (the synthetic town, 4 drives of 1 km):
# - local maps of the bank from neighbouring key frames (map_stride 2, not 20 frames at 10 Hz);
# - views within the drive's own lane (lateral +-2.5 m), both directions;
# - the encoder starts from the shipped model's (encoder.init_state: shipped; fresh place heads):
#   on the validation split the model alone after 400 steps reached SR 47.2 % and 81.1 % within 5 m,
#   against 22.6 % and 50.9 % for an encoder trained from scratch; 700 steps gave 49.1 / 88.7 %,
#   500 (and 250 denoiser steps) is what fits the 20 minutes of one core with the map;
# - fewer place cells (32) for a few hundred metres, and shorter stages, so that one CPU core trains
#   it in minutes.
recipe: staged
out_dir: runs/real
preset: small
model:
  num_rotations: 1
  cnn_stem: 32
  cnn_widths: [32, 64, 128, 256]
  cnn_blocks: [1, 1, 2, 2]
  pooling: mean
spacing: 2
seed: 0
threads: 1
bank:
  tuples_per_anchor: 4
  map_scans: 5
  map_stride: 2
  map_leaf: 0.4
  lateral_min: -2.5
  lateral_max: 2.5
  longitudinal: 2.0
  yaw_jitter: 10.0
  azimuth_bin: 0.5
  visible_margin: 0.5
  holdout: 0.25
  seed: 0
encoder:
  init_state: shipped     # the shipped model's encoder (bevdiffloc_core/models/bevdiffloc_small_synth.pt)
  steps: 500
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_steps: 50
  cells: 32
  heading_bins: 16
  label_smoothing: 0.1
  w_pose: 0.0
  w_offset: 1.0
  offset_scale: 10.0
  real_share: 0.5
  rotate: true
  max_shift: 4
  drop: 0.1
  checkpoint_every: 100
  seed: 0
database:
  copies: 15
  wide_copies: 0
  views: [0, 1, 2]
  standardise: false
denoiser:
  guide_k: 8
  class_guidance: false
  steps: 250
  batch_size: 128
  draws: 4
  lr: 1.0e-3
  warmup_steps: 50
  checkpoint_every: 100
  seed: 0
