"""Pose code for the diffusion model: (x, y, yaw) <-> [(x - mu_x)/s_x, (y - mu_y)/s_y, cos yaw, sin yaw].

Why (cos, sin) for yaw: the diffusion model predicts the noise eps added to the pose code, and the
denoised code is a continuous function of it. A raw yaw in (-pi, pi] jumps by 2 pi at the wrap, so
two nearly identical headings (179 and -179 degrees) would be far apart in code space and an L1
loss on eps would punish a correct answer; a sample drifting across the wrap would also be pulled
the long way round. (cos, sin) is continuous on the circle, bounded in [-1, 1] like the normalised
positions, and yaw = atan2(sin, cos) at decode needs no unit norm (any non-zero vector works).
Positions are normalised with the training set's mean and standard deviation so all four
components have comparable scale under the unit-variance noise of Eq. 4.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["PoseCodec", "POSE_DIM"]

POSE_DIM = 4


class PoseCodec:
    """Encode/decode planar poses in the map frame (metres, radians); numpy or torch in, same out."""

    def __init__(self, mean_xy, std_xy) -> None:
        mean = np.asarray(mean_xy, dtype=np.float64).reshape(-1)
        std = np.asarray(std_xy, dtype=np.float64).reshape(-1)
        if mean.shape != (2,) or std.shape != (2,):
            raise ValueError(f"pose stats need mean_xy and std_xy of length 2, got {mean_xy!r}, {std_xy!r}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
            raise ValueError(f"pose stats must be finite with std_xy > 0, got mean {mean}, std {std}")
        self.mean_xy = mean
        self.std_xy = std

    @classmethod
    def from_poses(cls, xy, min_std: float = 1.0) -> PoseCodec:
        """Statistics of training positions xy (N, 2+) in metres; std floored at ``min_std`` metres."""
        xy = np.asarray(xy, dtype=np.float64)[:, :2]
        if len(xy) == 0:
            raise ValueError("PoseCodec.from_poses needs at least one position")
        return cls(xy.mean(0), np.maximum(xy.std(0), min_std))

    def to_dict(self) -> dict:
        """``{"mean_xy": [mx, my], "std_xy": [sx, sy]}`` (plain floats, checkpoint-safe)."""
        return {"mean_xy": [float(v) for v in self.mean_xy], "std_xy": [float(v) for v in self.std_xy]}

    @classmethod
    def from_dict(cls, d: dict) -> PoseCodec:
        try:
            return cls(d["mean_xy"], d["std_xy"])
        except (KeyError, TypeError) as e:
            raise ValueError(f"pose stats must be a dict with mean_xy and std_xy, got {d!r}") from e

    def encode(self, xyyaw):
        """(..., 3) [x, y, yaw] -> (..., 4) pose code."""
        if isinstance(xyyaw, torch.Tensor):
            m = torch.as_tensor(self.mean_xy, dtype=xyyaw.dtype, device=xyyaw.device)
            s = torch.as_tensor(self.std_xy, dtype=xyyaw.dtype, device=xyyaw.device)
            yaw = xyyaw[..., 2:3]
            return torch.cat([(xyyaw[..., :2] - m) / s, torch.cos(yaw), torch.sin(yaw)], dim=-1)
        a = np.asarray(xyyaw, dtype=np.float64)
        if a.shape[-1] != 3:
            raise ValueError(f"PoseCodec.encode expects (..., 3) [x, y, yaw], got shape {a.shape}")
        yaw = a[..., 2:3]
        return np.concatenate([(a[..., :2] - self.mean_xy) / self.std_xy, np.cos(yaw), np.sin(yaw)], axis=-1)

    def decode(self, code):
        """(..., 4) pose code -> (..., 3) [x, y, yaw], yaw = atan2(sin, cos) in (-pi, pi]."""
        if isinstance(code, torch.Tensor):
            m = torch.as_tensor(self.mean_xy, dtype=code.dtype, device=code.device)
            s = torch.as_tensor(self.std_xy, dtype=code.dtype, device=code.device)
            yaw = torch.atan2(code[..., 3:4], code[..., 2:3])
            return torch.cat([code[..., :2] * s + m, yaw], dim=-1)
        c = np.asarray(code, dtype=np.float64)
        if c.shape[-1] != POSE_DIM:
            raise ValueError(f"PoseCodec.decode expects (..., 4) codes, got shape {c.shape}")
        yaw = np.arctan2(c[..., 3:4], c[..., 2:3])
        return np.concatenate([c[..., :2] * self.std_xy + self.mean_xy, yaw], axis=-1)
