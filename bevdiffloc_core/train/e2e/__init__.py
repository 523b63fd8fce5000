"""The paper's end-to-end recipe (Sec. IV-A): encoder and denoiser trained together on tuples, on CPU,
one GPU or torchrun DDP (``train --config config/train_paper.yaml``).

:mod:`.trainer` runs it; beside it: :mod:`.state` (the resumable state file), :mod:`.objective` (the
loss and its auxiliary head), :mod:`.distributed` (process group, synchronised BatchNorm),
:mod:`.loader` (rank-sliced loading), :mod:`.log` (CSV / TensorBoard), :mod:`.validation`.
"""
