"""The staged recipe a CPU can afford (``train --config config/train_small.yaml``).

Stages, in order, each resumable from its state in the run folder:

1. view bank (:mod:`.bank`): stitched-map view tuples with occlusion, rendered once per bank config;
2. encoder (:mod:`.encoder`): MFA + pooling trained on single views, cell / heading / offset heads;
3. feature cache (:mod:`.features`): every real frame and bank view encoded once;
4. feature database (:func:`.recipe.database`): real frames, augmented encodings, bank views;
5. denoiser (:mod:`.denoiser`): Eq. 7 on cached features, with retrieval guidance.

:mod:`.recipe` chains them (:func:`run_all`); the parts both recipes share (dataset, augmentation,
configuration helpers, the resumable step loop) live one level up in ``bevdiffloc_core.train``.
"""

from .recipe import *  # noqa: F403
from .recipe import __all__  # noqa: F401
