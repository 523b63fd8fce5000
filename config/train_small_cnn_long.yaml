# The shipped model, second step: the encoder of train_small_cnn.yaml (runs/small_cnn) trained
# 4,000 more steps (a new cosine cycle from lr 7e-4, new draws: encoder.seed 1), then its own feature
# cache, database (real frames, 15 + 15 wide augmented encodings each, bank views) and denoiser.
# Two resumable commands, about 3.3 hours of one core in all:
#   train --config config/train_small_cnn.yaml          # runs/small_cnn (encoder 3,600 steps)
#   train --config config/train_small_cnn_long.yaml     # runs/small_cnn_long (encoder +4,000 steps)
# Everything but out_dir and the encoder's steps / lr / seed / init_state comes from train_small_cnn.yaml.
base: train_small_cnn.yaml
out_dir: runs/small_cnn_long
encoder:
  init_state: runs/small_cnn/encoder_state.pt   # the first command's encoder
  steps: 4000
  lr: 7.0e-4
  seed: 1                 # new draws, not the first run's batches again
