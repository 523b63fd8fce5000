"""Maximum Feature Aggregation (MFA, paper Eq. 2) over a ResNet-style CNN trunk.

F_MFA = max_{r in R} R_r^{-1} o phi(R_r o I), then L2 normalisation over channels.

Rotation set for N_R = 8: {0, 45, ..., 315} degrees. Multiples of 90 degrees use ``torch.rot90``
(exact, no resampling). The 45-degree image is resampled once with ``grid_sample`` on a
precomputed grid, and 135/225/315 are ``rot90`` of that 45-degree image, so the set of rotated
inputs is closed under 90-degree turns: rotating the input by 90 degrees permutes the set, and the
max over the set is then exactly 90-degree equivariant whatever the CNN weights are (up to float
rounding of the bilinear weights). All rotations go through the CNN as one batch.

Image axes: (row, col) = (-x, -y) of the sensor frame (REFERENCE §1), so ``torch.rot90(img, 1,
dims=(-2, -1))`` is a counter-clockwise turn of the image as displayed, i.e. the BEV of the cloud
rotated by +90 degrees about z.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BasicBlock", "ResNetTrunk", "MFA", "fused_conv", "rotation_grid", "trunk_output_size"]


def conv_out(n: int, kernel: int, stride: int, padding: int) -> int:
    """Spatial size after a convolution/pooling (floor mode)."""
    return (n + 2 * padding - kernel) // stride + 1


def trunk_output_size(n: int, num_layers: int) -> int:
    """Feature-map side of :class:`ResNetTrunk` for an n x n input (stem /2, maxpool /2, /2 per layer > 1)."""
    n = conv_out(n, 7, 2, 3)
    n = conv_out(n, 3, 2, 1)
    for _ in range(num_layers - 1):
        n = conv_out(n, 3, 2, 1)
    return n


def fused_conv(x: torch.Tensor, conv: nn.Conv2d, other: torch.Tensor | None = None,
               relu: bool = True) -> torch.Tensor:
    """conv(x) [+ other] [then ReLU] in one oneDNN call (inference; BatchNorm already folded).

    ``torch.ops.mkldnn._convolution_pointwise`` fuses the ReLU and the residual add into the
    convolution (2.5x faster than separate ops in bfloat16, measured); plain ops where it is missing.
    """
    pad, stride, dil = list(conv.padding), list(conv.stride), list(conv.dilation)
    try:
        if other is None:
            return torch.ops.mkldnn._convolution_pointwise(x, conv.weight, conv.bias, pad, stride, dil,
                                                           conv.groups, "relu" if relu else "none", [], "")
        return torch.ops.mkldnn._convolution_pointwise.binary(x, other, conv.weight, conv.bias, pad, stride,
                                                              dil, conv.groups, "add", 1.0,
                                                              "relu" if relu else None, [], "")
    except (RuntimeError, AttributeError, NotImplementedError):
        y = conv(x) if other is None else conv(x) + other
        return F.relu(y) if relu else y


class BasicBlock(nn.Module):
    """ResNet basic block: 3x3 conv-BN-ReLU, 3x3 conv-BN, identity (or 1x1 projection), ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        self.fused = False  # set on inference copies whose BatchNorms are folded into the convs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused:
            idt = x if self.down is None else fused_conv(x, self.down[0], relu=False)
            return fused_conv(fused_conv(x, self.conv1), self.conv2, other=idt)
        idt = x if self.down is None else self.down(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + idt, inplace=True)


class ResNetTrunk(nn.Module):
    """ResNet stem + layers, shaped like ResNet-34's stem + layer1 + layer2 by default.

    conv 7x7/2 (1 -> stem) - BN - ReLU - maxpool 3x3/2 - layer1 (blocks[0] x widths[0], stride 1)
    - layer2 (blocks[1] x widths[1], stride 2) - ...; 250 x 250 -> 32 x 32 with two layers.
    Input (B, 1, H, W) in [0, 1]; output (B, widths[-1], h, w), non-negative (ends in ReLU).
    """

    def __init__(self, in_channels: int = 1, stem: int = 64, widths=(64, 128), blocks=(3, 4)) -> None:
        super().__init__()
        if len(widths) != len(blocks) or not widths:
            raise ValueError(f"cnn widths {widths} and blocks {blocks} must be non-empty and of equal length")
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, stem, 7, 2, 3, bias=False),
            nn.BatchNorm2d(stem),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        layers, cin = [], stem
        for i, (w, n) in enumerate(zip(widths, blocks, strict=True)):
            stride = 1 if i == 0 else 2
            blks = [BasicBlock(cin, w, stride)] + [BasicBlock(w, w) for _ in range(n - 1)]
            layers.append(nn.Sequential(*blks))
            cin = w
        self.layers = nn.Sequential(*layers)
        self.out_channels = cin
        self.fused = False

    def fuse(self) -> None:
        """Switch to fused conv+ReLU(+add) kernels; call only after folding the BatchNorms."""
        if any(isinstance(m, nn.BatchNorm2d) for m in self.modules()):
            raise ValueError("ResNetTrunk.fuse() needs the BatchNorms folded into the convs first "
                             "(network.fold_batchnorm)")
        self.fused = True
        for blk in self.layers.modules():
            if isinstance(blk, BasicBlock):
                blk.fused = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused:
            return self.layers(self.stem[3](fused_conv(x, self.stem[0])))
        return self.layers(self.stem(x))


def rotation_grid(size: int, angle: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """Sampling grid (1, size, size, 2) for ``grid_sample`` that turns a square image by ``angle``.

    ``angle`` in radians, counter-clockwise as displayed (the same sense as ``torch.rot90`` with
    dims=(-2, -1)), about the image centre, align_corners=False. Output pixel p samples the input at
    R(-angle) p. Built in float64 from pixel-centre coordinates that are symmetric about the centre,
    so the grid of a 90-degree-turned pixel is exactly the turned grid entry.
    """
    c = (torch.arange(size, dtype=torch.float64) * 2 + 1) / size - 1  # pixel centres in (-1, 1)
    yy, xx = torch.meshgrid(c, c, indexing="ij")  # yy: row (down), xx: col (right)
    ca, sa = math.cos(angle), math.sin(angle)
    # Display coordinates (u right, v up) = (xx, -yy). Source = R(-angle) (u, v).
    u, v = xx, -yy
    us = ca * u + sa * v
    vs = -sa * u + ca * v
    grid = torch.stack([us, -vs], dim=-1).unsqueeze(0)
    return grid.to(dtype=dtype, device=device)


class MFA(nn.Module):
    """Rotate-CNN-unrotate-max feature aggregation (Eq. 2) with channel-wise L2 normalisation.

    Args:
        trunk: the weight-shared CNN phi.
        num_rotations: N_R. 1 = plain CNN (ablation: no MFA, same modules). 2, 4 and 8 use the exact
            ``rot90`` path (8 adds the 45-degree resampled image); other counts resample every angle.
        image_size: BEV side (pixels), to precompute the resampling grids.
        feature_size: side of the trunk's output map for that image.
    """

    def __init__(self, trunk: ResNetTrunk, num_rotations: int, image_size: int, feature_size: int) -> None:
        super().__init__()
        if num_rotations < 1:
            raise ValueError(f"num_rotations must be >= 1, got {num_rotations}")
        self.trunk = trunk
        self.num_rotations = int(num_rotations)
        self.image_size = int(image_size)
        self.feature_size = int(feature_size)
        self.channels_last = False  # set by BEVDiffLoc.inference_copy
        if self.num_rotations == 8:
            q = math.pi / 4
            self.register_buffer("grid_img", rotation_grid(self.image_size, q), persistent=False)
            self.register_buffer("grid_feat_inv", rotation_grid(self.feature_size, -q), persistent=False)

    @property
    def out_channels(self) -> int:
        return self.trunk.out_channels

    def _grid(self, name: str, size: int, angle: float, like: torch.Tensor) -> torch.Tensor:
        buf = getattr(self, name, None)
        if buf is not None and buf.shape[1] == size:
            return buf.to(like.dtype)
        return rotation_grid(size, angle, dtype=like.dtype, device=like.device)

    def _cnn(self, x: torch.Tensor) -> torch.Tensor:
        """phi on a batch of images, in the trunk's dtype/memory format; float32 out."""
        dtype = self.trunk.stem[0].weight.dtype
        if self.channels_last:
            x = x.to(dtype=dtype, memory_format=torch.channels_last)
        elif x.dtype != dtype:
            x = x.to(dtype)
        return self.trunk(x).float()

    @staticmethod
    def _turn(x: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        return F.grid_sample(x, grid.expand(x.shape[0], -1, -1, -1), mode="bilinear",
                             padding_mode="zeros", align_corners=False)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """img (B, 1, H, W) -> F_MFA (B, C, h, w), unit L2 norm over C where non-zero."""
        if img.dim() != 4:
            raise ValueError(f"MFA expects images (B, 1, H, W), got shape {tuple(img.shape)}")
        n = self.num_rotations
        if n == 1:
            feat = self._cnn(img)
        elif n not in (2, 4, 8):
            feat = self._forward_resample(img)
        else:
            feat = self._forward_exact(img)
        return F.normalize(feat, p=2.0, dim=1, eps=1e-6)

    def _forward_exact(self, img: torch.Tensor) -> torch.Tensor:
        b = img.shape[0]
        n = self.num_rotations
        step = 2 if n == 2 else 1  # rot90 multiples used: n=2 -> {0, 2}; n=4, 8 -> {0, 1, 2, 3}
        turns = list(range(0, 4, step))
        base = img
        if n == 8:
            base = torch.cat([img, self._turn(img, self._grid("grid_img", img.shape[-1], math.pi / 4, img))])
        stack = torch.cat([torch.rot90(base, k, dims=(-2, -1)) for k in turns])
        f = self._cnn(stack)
        nb = base.shape[0]
        back = [torch.rot90(f[i * nb:(i + 1) * nb], -k, dims=(-2, -1)) for i, k in enumerate(turns)]
        if n == 8:
            straight = torch.stack([t[:b] for t in back])  # (4, B, C, h, w)
            diag = torch.cat([t[b:] for t in back])  # (4B, C, h, w), still turned by +45 degrees
            grid = self._grid("grid_feat_inv", diag.shape[-1], -math.pi / 4, diag)
            diag = self._turn(diag, grid).view_as(straight)
            return torch.maximum(straight.amax(0), diag.amax(0))
        return torch.stack(back).amax(0)

    def _forward_resample(self, img: torch.Tensor) -> torch.Tensor:
        n = self.num_rotations
        angles = [2 * math.pi * r / n for r in range(n)]
        stack = torch.cat([self._turn(img, rotation_grid(img.shape[-1], a, img.dtype, img.device))
                           for a in angles])
        f = self._cnn(stack).chunk(n)
        back = [self._turn(fr, rotation_grid(fr.shape[-1], -a, fr.dtype, fr.device))
                for fr, a in zip(f, angles, strict=True)]
        return torch.stack(back).amax(0)
