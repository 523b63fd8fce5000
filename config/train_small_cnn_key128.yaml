# Towards a 25 MB model (docs/results/bench/compact.md): the shipped encoder (its third cycle) with a
# learned linear projection of its 256-d feature onto 128 (model.feature_proj), trained with the place
# loss as a fourth cycle, so that the database's keys are 128-d with no projection after training. The
# database is kept whole (219,585 entries, 28 MB of int8 keys); compact_checkpoint thins it by pose cell
# for the sizes compared in docs/results/bench/compact.md. Measured on 2026-12-21: the model alone
# 59.6 % on the validation drives against the shipped model's 68.9 %, so the line is not continued.
# One resumable command, about 2 hours of one core, from a folder that holds data/synth:
#   train --config config/train_small_cnn_key128.yaml
base: train_small_cnn_long2.yaml
out_dir: runs/small_cnn_key128
model:
  feature_proj: 128
encoder:
  init_state: shipped     # the shipped model's encoder; the projection and the place heads start fresh
  seed: 3                 # new draws, not the shipped cycles' batches again
