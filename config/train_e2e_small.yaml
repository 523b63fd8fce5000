# Small preset on the synthetic benchmark (data/synth, `make_benchmark`), sized for a 2-core CPU shared
# with other work: about an hour of training, resumable (run the same command again after a stop).
#   train --config config/train_e2e_small.yaml
# The paper's recipe (AdamW 5e-4, wd 0.01, warm-up then cosine, batch 16, clip 1.0) on a shorter
# schedule: 50 epochs of 1,600 tuples drawn afresh from the ~5,400 training tuples.
train_bags:
  - data/synth/train_00
  - data/synth/train_01
  - data/synth/train_02
  - data/synth/train_03
out_dir: runs/small
cache_dir: data/cache
preset: small
# N_R = 1 (plain CNN, the preset's modules without the rotation set) instead of the preset's 8: about
# 3x less CPU per step. With N_R = 4 (exact 90-degree MFA) the encoder had learnt no position after 500
# steps (1.7 s each); learning to place 5,400 frames needs several thousand steps, which only the
# plain CNN reaches in this budget. Rotation robustness comes from the augmentation (real scans turned
# by up to 180 degrees, stitched views at uniform yaw).
model:
  num_rotations: 1
mfa: true
spacing: 2
epochs: 50
tuples_per_epoch: 1600
batch_size: 16
lr: 5.0e-4
weight_decay: 0.01
warmup_epochs: 1
min_lr: 0.0
grad_clip: 1.0
amp: true
cpu_bf16: false           # bfloat16 autocast on the CPU: faster on AVX512-BF16/AMX CPUs, accuracy not compared
seed: 0
device: auto
threads: 1
num_workers: 1
checkpoint_every: 1
checkpoint_every_steps: 0
val_every: 5
val_tuples: 64
val_samples: 8
val_steps: 10
cache_images: true
# Auxiliary L1 regression of each frame's pose code from its feature (a head outside the model): with
# the Eq. 7 loss alone the denoiser had not started to use the image features after 600 steps
# (loss with shuffled features = with the true ones, SR 0 on training frames), far too slow for this
# budget. 0 gives the paper's loss alone.
aux_pose_weight: 1.0
augment:
  enabled: true
  stitch_prob: 0.3        # stitched-map views (M = 5 scans, S = 20 frames apart)
  map_scans: 5
  map_stride: 20
  tau: 2.0                # metres; test lanes lie within a few metres of the training lanes
  center: anchor
  yaw_uniform: true       # stitched views: yaw ~ U[0, 2 pi)
  rotate_prob: 0.6        # real tuples turned by U(-180, 180) degrees, labels yaw - psi
  rotate_max_deg: 180.0
