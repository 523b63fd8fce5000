""":class:`FeatureDatabase`: the model's feature database, reached through one interface.

The staged model stores a database in its checkpoint (``BEVDiffLoc.db_keys``: unit-norm features
of the training frames and of the bank views rendered from them, int8; ``db_codes``: their pose
codes). The denoiser's retrieval guidance looks it up (``BEVDiffLoc.retrieve``); the map verifier
takes its neighbours as pose hypotheses. Both go through the same lookup, so a neighbour the
denoiser is guided by is a hypothesis the verifier can try.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["FeatureDatabase"]


class FeatureDatabase:
    """Nearest database entries of a feature, as poses in the map frame.

    ``model``: a :class:`~bevdiffloc_core.model.network.BEVDiffLoc` with a database (``config.db_size``
    > 0); ``codec``: the checkpoint's :class:`~bevdiffloc_core.model.posecode.PoseCodec`. Read-only,
    so one object may be shared by threads.
    """

    def __init__(self, model, codec) -> None:
        if not int(getattr(model.config, "db_size", 0) or 0):
            raise ValueError(f"model preset {model.config.name!r} has no feature database "
                             "(config.db_size = 0); train it with the staged recipe to get one")
        self.model = model
        self.poses = codec.decode(model.db_codes.detach().double().cpu().numpy())  # (N, 3) x, y, yaw

    def __len__(self) -> int:
        return len(self.poses)

    def query(self, features: torch.Tensor, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Features (..., D) -> (cosine similarities (..., k), indices (..., k)), best first."""
        k = int(min(max(1, k), len(self)))
        with torch.inference_mode():
            sims, idx = self.model.retrieve(torch.as_tensor(features), k)
        return sims.cpu().numpy(), idx.cpu().numpy()

    def neighbours(self, feature: torch.Tensor, k: int) -> tuple[np.ndarray, np.ndarray]:
        """One feature (D,) -> (poses (k, 3) [x, y, yaw] in the map frame, similarities (k,)), best first."""
        sims, idx = self.query(torch.as_tensor(feature).reshape(1, -1), k)
        return self.poses[idx[0]], sims[0]
