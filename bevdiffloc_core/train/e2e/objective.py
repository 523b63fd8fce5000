"""The training objective: the paper's Eq. 7 loss per sample, plus an optional auxiliary pose head.

The auxiliary head is a 2-layer MLP that regresses a frame's pose code (4,) from its feature F_P
(D,); it lives outside the model and its checkpoint (the training state keeps it as
``aux_head``), so a model trained with it loads and localises like any other.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...model.network import BEVDiffLoc

__all__ = ["AUX_HIDDEN", "LossModule", "aux_pose_head"]

AUX_HIDDEN = 256  # hidden width of the auxiliary head


def aux_pose_head(feature_dim: int, pose_dim: int) -> nn.Sequential:
    """The auxiliary pose head: (…, feature_dim) F_P -> (…, pose_dim) pose code.

    Linear(D, 256) -> ReLU -> Linear(256, P); its state_dict keys are ``0.weight, 0.bias, 2.weight,
    2.bias`` (the ``aux_head`` entry of a training state).
    """
    return nn.Sequential(nn.Linear(feature_dim, AUX_HIDDEN), nn.ReLU(), nn.Linear(AUX_HIDDEN, pose_dim))


class LossModule(nn.Module):
    """model + per-sample loss: what DDP wraps (its forward is the whole training objective).

    aux_weight > 0 adds the auxiliary head (:func:`aux_pose_head`, not part of the model or its
    checkpoint) that regresses each frame's pose code from its feature F_P with an L1 loss: a direct
    training signal for the encoder, which the Eq. 7 loss reaches only through the denoiser.
    """

    def __init__(self, model: BEVDiffLoc, aux_weight: float = 0.0) -> None:
        super().__init__()
        self.model = model
        self.aux_weight = float(aux_weight)
        d, p = model.config.feature_dim, model.config.pose_dim
        self.aux = aux_pose_head(d, p) if aux_weight > 0 else None

    def forward(self, images: torch.Tensor, x0: torch.Tensor, seeds: list[int]) -> torch.Tensor:
        """images (b, T, 1, H, W), x0 (b, T, 4) pose codes -> mean of the per-sample losses (Eq. 7).

        Sample i draws its diffusion step and noise from a generator seeded with seeds[i], so the
        loss of a sample does not depend on the rest of its batch (DDP split, resume).
        """
        b, t = images.shape[:2]
        feats = self.model.encode(images.flatten(0, 1)).view(b, t, -1)
        gens = [torch.Generator(device=images.device).manual_seed(int(s)) for s in seeds]
        losses = [
            self.model.loss(feats[i : i + 1], x0[i : i + 1].to(feats.dtype), generator=g)
            for i, g in enumerate(gens)
        ]
        loss = torch.stack(losses).float().mean()
        if self.aux is not None:
            loss = loss + self.aux_weight * F.l1_loss(self.aux(feats).float(), x0.float())
        return loss
