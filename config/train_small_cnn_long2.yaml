# The shipped model, third step: the encoder of train_small_cnn_long.yaml (runs/small_cnn_long) trained
# 4,000 more steps (a new cosine cycle from lr 7e-4, new draws: encoder.seed 2), then its own feature
# cache, database (real frames, 15 + 15 wide augmented encodings each, bank views) and denoiser.
# Three resumable commands, about 5 hours of one core in all:
#   train --config config/train_small_cnn.yaml          # runs/small_cnn (encoder 3,600 steps)
#   train --config config/train_small_cnn_long.yaml     # runs/small_cnn_long (encoder +4,000 steps)
#   train --config config/train_small_cnn_long2.yaml    # runs/small_cnn_long2 (encoder +4,000 steps)
# Everything but out_dir and the encoder's seed / init_state comes from train_small_cnn_long.yaml.
base: train_small_cnn_long.yaml
out_dir: runs/small_cnn_long2
encoder:
  init_state: runs/small_cnn_long/encoder_state.pt   # the second command's encoder
  seed: 2                 # new draws, not the earlier runs' batches again
