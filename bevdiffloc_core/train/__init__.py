"""Training BEVDiffLoc: two recipes, and the parts they share.

- :mod:`.staged`: the recipe a CPU can afford, stage by stage on cached features (the shipped model);
- :mod:`.e2e`: the paper's end-to-end recipe (CPU, one GPU or torchrun DDP).

Shared: :mod:`.dataset` (training bags -> voxelised sequences, tuples, pose statistics),
:mod:`.augment` (stitched-map augmentation), :mod:`.imageaug` (exact image-space augmentation),
:mod:`.config` (train configs, YAML, the learning-rate schedule), :mod:`.loop` (the resumable step
loop of the staged stages).

``bevdiffloc_core.cli.train`` picks the recipe from the config's ``recipe`` key.
"""
