"""Report tools: the code behind the figures and tables of ``docs/results`` (which holds only their
outputs). Run from the repository root as modules, e.g. ``python -m tools.direction_split --help``.

- ``diagnose_features``: encoder or denoiser, where a trained model loses the pose;
- ``nuisance_probe``: re-simulated training views with one factor changed, scored;
- ``direction_split``: test errors split by driving direction relative to training;
- ``plot_chain``: the learning curve of a chain of training runs.
"""
