"""Report tools: the code behind the figures and tables of ``docs/results`` (which holds only their
outputs). Run from the repository root as modules, e.g. ``python -m tools.direction_split --help``.

- ``model_alone``: the model alone (the node's poses with ``map: none``) on whole drives, and the fit
  of its covariance;
- ``map_eval``: the node's poses with the map, tracking and global, on whole drives;
- ``real_eval``: a real-scan test bag in the three modes, with the oracle row and plots;
- ``direction_split``: test errors split by driving direction relative to training;
- ``lookup_ablation``: the database lookup, one choice changed at a time;
- ``plot_staged``: the learning curves of a staged training run.
"""
