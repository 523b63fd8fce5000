# The paper's recipe (Sec. IV-A) with the paper preset (250 x 250 BEV, ResNet-34 stem+layer1+layer2,
# ViT-S, denoiser 512 x 8): for a GPU, or several through torchrun (batch split across ranks).
#   train --config config/train_paper.yaml --train-bags BAG... --out runs/paper
#   torchrun --nproc_per_node=4 -m bevdiffloc_core.cli.train --config config/train_paper.yaml
train_bags:
  - data/synth/train_00
  - data/synth/train_01
  - data/synth/train_02
  - data/synth/train_03
out_dir: runs/paper
cache_dir: data/cache
preset: paper
mfa: true
spacing: 2
epochs: 150
tuples_per_epoch: null    # every tuple once an epoch
batch_size: 16
lr: 5.0e-4
weight_decay: 0.01
warmup_epochs: 5
min_lr: 0.0
grad_clip: 1.0
amp: true                 # fp16 autocast + loss scaling on CUDA (ignored on CPU)
seed: 0
device: auto
threads: null
num_workers: 4
checkpoint_every: 5
checkpoint_every_steps: 0
val_every: 5
val_tuples: 256
val_samples: 8
val_steps: 10
cache_images: true
aux_pose_weight: 0.0      # the paper's Eq. 7 loss alone
augment:
  enabled: true
  stitch_prob: 0.5
  map_scans: 5            # M
  map_stride: 20          # S
  tau: null               # the window's own position spread (reference implementation)
  center: window
  yaw_uniform: true
  rotate_prob: 0.5
  rotate_max_deg: 45.0
