# Fine-tuning the small preset on the synthetic benchmark from a training state (model + auxiliary
# head; optimiser and schedule start afresh): a second warm-up + cosine at a lower peak learning rate,
# with clutter drop-out on. Same data and model as config/train_e2e_small.yaml, its base.
# The shipped model came from three runs, each resumable (run the same command again after a stop):
#   train --config config/train_e2e_small.yaml                # runs/small: 50 epochs, then resumed with
#                                                         # --set epochs=75, 130, 150, 115 (report, run 3)
#   train --config config/train_e2e_small.yaml --set out_dir=runs/ft_clutter \
#         --set init_checkpoint=runs/small/last_state.pt --set lr=2.0e-4 --set warmup_epochs=0.5 \
#         --set epochs=20 --set val_every=10 --set augment.clutter_prob=0.5      # stage 1
#   train --config config/finetune_small.yaml                                     # stage 2: runs/ft2
base: train_e2e_small.yaml
out_dir: runs/ft2
init_checkpoint: runs/ft_clutter/last_state.pt
epochs: 40
lr: 1.5e-4
warmup_epochs: 0.5
seed: 1
val_every: 10
augment:
  clutter_prob: 0.5       # low points inside ~6 car-sized boxes removed from every view of the tuple
  clutter_boxes: 6.0
  clutter_radius: 30.0
  clutter_height: 0.5
