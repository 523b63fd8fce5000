# Fine-tuning the staged small model's encoder with the cell-offset regression (encoder.w_offset),
# then a new feature cache and denoiser. The shipped model came from two resumable commands:
#   train --config config/train_small.yaml            # runs/small: bank, encoder 3500 steps, denoiser
#   train --config config/finetune_staged_small.yaml  # runs/small_ft: encoder +900 steps from it
# Everything but the encoder's init_state / steps / lr / w_offset and out_dir repeats train_small.yaml.
recipe: staged
train_bags:
  - data/synth/train_00
  - data/synth/train_01
  - data/synth/train_02
  - data/synth/train_03
out_dir: runs/small_ft
cache_dir: data/cache
preset: small
model:
  num_rotations: 1        # plain CNN: MFA N_R = 4 costs 2.2x a step and placed held-out views worse
  cnn_stem: 32            # a wider CNN and a 2-layer ViT cost the same as the preset's 16/32 + 4 layers
  cnn_widths: [32, 64]
  vit_depth: 2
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
  init_state: runs/small/encoder_state.pt
  steps: 900
  batch_size: 64
  lr: 5.0e-4
  weight_decay: 0.01
  warmup_steps: 50
  w_offset: 1.0           # offset from the cell centre in units of 10 m: the lateral position
  offset_scale: 10.0
  cells: 64
  heading_bins: 16
  label_smoothing: 0.1
  real_share: 0.3
  rotate: true
  max_shift: 4
  drop: 0.1
  checkpoint_every: 100
  seed: 0
database:
  copies: 0               # augmented encodings of each real frame
  views: [0, 1, 2]        # every view of the encoder split's bank tuples
  standardise: false
denoiser:
  guide_k: 8
  class_guidance: false
  steps: 1000
  batch_size: 128
  draws: 4
  lr: 1.0e-3
  warmup_steps: 100
  checkpoint_every: 100
  seed: 0
