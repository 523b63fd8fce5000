# The staged recipe with the plain-CNN encoder of REFERENCE §12b (bevdiffloc_core/train/staged/recipe.py),
# small preset, synthetic benchmark (data/synth from `make_benchmark`). One resumable command:
#   train --config config/train_small_cnn.yaml
# It differs from train_small.yaml in the encoder only:
# - F_P is the mean of the CNN map over locations (model.pooling: mean), no ViT: a deeper 4-layer
#   CNN (32/64/128/256 channels, 2.7 M parameters) at about the same cost a step;
# - the objective is REFERENCE §12b's: place cells, heading bins and the offset from the cell centre
#   (w_offset) from the start, no pose-code regression;
# - half the views are real scans (train_small.yaml: 30 %).
# The measurements behind each choice: docs/results/synth_small/report.md.
recipe: staged
train_bags:
  - data/synth/train_00
  - data/synth/train_01
  - data/synth/train_02
  - data/synth/train_03
out_dir: runs/small_cnn
cache_dir: data/cache
preset: small
model:
  num_rotations: 1        # plain CNN: MFA N_R = 4 costs 2.2x a step and placed held-out views worse
  cnn_stem: 32
  cnn_widths: [32, 64, 128, 256]
  cnn_blocks: [1, 1, 2, 2]
  pooling: mean           # F_P = the CNN's pooled feature (D = 256)
spacing: 2
seed: 0
threads: 1
bank:
  tuples_per_anchor: 4    # 2 along the training direction, 2 the other way (reverse frame order)
  map_scans: 5
  map_stride: 20
  map_leaf: 0.4
  lateral_min: -4.0       # metres left of the training lane: the whole 12 m street
  lateral_max: 8.0
  longitudinal: 1.0
  yaw_jitter: 10.0        # degrees around either direction; 90-degree turns in the encoder stage
  azimuth_bin: 0.5
  visible_margin: 0.5
  holdout: 0.25           # tuples kept from the encoder stage: the denoiser trains on them
  seed: 0
encoder:
  steps: 3600
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_steps: 100
  cells: 64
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
  copies: 15              # augmented encodings of each real frame (REFERENCE §12b: 16 in all)
  wide_copies: 15         # 15 more with shifts of up to 8 px (6.4 m): they reach the other lanes, where
  wide_shift: 8           # the opposite-direction drives run (lookup SR +7.1 points on validation)
  views: [0, 1, 2]        # every view of the encoder split's bank tuples
  standardise: false
  thin_cell: 0.0          # > 0: one entry per pose cell of thin_cell m x thin_yaw degrees (a smaller
  thin_yaw: 10.0          # database; docs/results/bench/compact.md); dims > 0 projects the keys
denoiser:
  guide_k: 8
  class_guidance: false
  steps: 1000              # 6.5 min on one core (the shipped ViT model's fine-tune ran 1000)
  batch_size: 128
  draws: 4
  lr: 1.0e-3
  warmup_steps: 100
  checkpoint_every: 100
  seed: 0
