# Fine-tuning the small preset on the synthetic benchmark from a training state (model + auxiliary
# head; optimiser and schedule start afresh): a second warm-up + cosine at a lower peak learning rate,
# with clutter drop-out on. Same data and model as config/train_e2e_small.yaml, whose keys it repeats.
# The shipped model came from three runs, each resumable (run the same command again after a stop):
#   train --config config/train_e2e_small.yaml                # runs/small: 50 epochs, then resumed with
#                                                         # --set epochs=75, 130, 150, 115 (report, run 3)
#   train --config config/train_e2e_small.yaml --set out_dir=runs/ft_clutter \
#         --set init_checkpoint=runs/small/last_state.pt --set lr=2.0e-4 --set warmup_epochs=0.5 \
#         --set epochs=20 --set val_every=10 --set augment.clutter_prob=0.5      # stage 1
#   train --config config/finetune_small.yaml                                     # stage 2: runs/ft2
train_bags:
  - data/synth/train_00
  - data/synth/train_01
  - data/synth/train_02
  - data/synth/train_03
out_dir: runs/ft2
init_checkpoint: runs/ft_clutter/last_state.pt
cache_dir: data/cache
preset: small
model:
  num_rotations: 1
mfa: true
spacing: 2
epochs: 40
tuples_per_epoch: 1600
batch_size: 16
lr: 1.5e-4
weight_decay: 0.01
warmup_epochs: 0.5
min_lr: 0.0
grad_clip: 1.0
amp: true
cpu_bf16: false
seed: 1
device: auto
threads: 1
num_workers: 1
checkpoint_every: 1
checkpoint_every_steps: 0
val_every: 10
val_tuples: 64
val_samples: 8
val_steps: 10
cache_images: true
aux_pose_weight: 1.0
augment:
  enabled: true
  stitch_prob: 0.3
  map_scans: 5
  map_stride: 20
  tau: 2.0
  center: anchor
  yaw_uniform: true
  rotate_prob: 0.6
  rotate_max_deg: 180.0
  clutter_prob: 0.5       # low points inside ~6 car-sized boxes removed from every view of the tuple
  clutter_boxes: 6.0
  clutter_radius: 30.0
  clutter_height: 0.5
