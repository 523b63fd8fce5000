# Fine-tuning the staged small model's encoder with the cell-offset regression (encoder.w_offset),
# then a new feature cache and denoiser. The shipped model came from two resumable commands:
#   train --config config/train_small.yaml            # runs/small: bank, encoder 3500 steps, denoiser
#   train --config config/finetune_staged_small.yaml  # runs/small_ft: encoder +900 steps from it
# Everything but out_dir, the encoder's init_state / steps / lr / warm-up / w_offset and the denoiser's
# steps comes from train_small.yaml.
base: train_small.yaml
out_dir: runs/small_ft
encoder:
  init_state: runs/small/encoder_state.pt
  steps: 900
  lr: 5.0e-4
  warmup_steps: 50
  w_offset: 1.0           # offset from the cell centre in units of 10 m: the lateral position
  offset_scale: 10.0
denoiser:
  steps: 1000
