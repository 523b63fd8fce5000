# The staged recipe for a CPU (bevdiffloc_core/train/staged/recipe.py), small preset, synthetic benchmark
# (data/synth from `make_benchmark`). One command runs every stage; rerun it after a stop and each
# stage resumes from its state in out_dir (the view bank is reused from cache_dir):
#   train --config config/train_small.yaml
# 1. view bank: stitched-map view tuples with occlusion, 4 per training frame (12x the real scans)
# 2. encoder: plain CNN + ViT (N_R = 1 measured better than MFA N_R = 4 at equal CPU time), cell /
#    heading classification + pose regression on single views, image-space augmentation
# 3. feature cache: every real frame and bank view encoded once
# 4. denoiser: Eq. 7 on cached features of held-out bank tuples, retrieval guidance
# The measurements behind each choice: docs/results/synth_small/report.md.
recipe: staged
train_bags:
  - data/synth/train_00
  - data/synth/train_01
  - data/synth/train_02
  - data/synth/train_03
out_dir: runs/small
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
  steps: 3500
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_steps: 100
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
  steps: 1500
  batch_size: 128
  draws: 4
  lr: 1.0e-3
  warmup_steps: 100
  checkpoint_every: 100
  seed: 0
