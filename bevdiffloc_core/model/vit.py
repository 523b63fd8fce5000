"""Vision Transformer over the MFA map with a non-linear conv stem and gated pooling (paper Eq. 3).

Conv stem (Xiao et al., NeurIPS 2021): 3x3 stride-2 conv-BN-ReLU stages until the map is the
token grid (8 x 8 by default; an adaptive average pool fixes odd sizes), then a 1x1 conv to d.
Tokens get a learned positional embedding and pass a pre-norm TransformerEncoder (GELU MLP,
ratio 4) with a final LayerNorm. Gated pooling: F_P = GAP(F + sigmoid(FC(F)) * F) (Eq. 3).

Initialisation (from scratch, no pretrained weights): Linear weights and the positional embedding
truncated-normal std 0.02, biases 0; LayerNorm weight 1, bias 0; attention in-projections
truncated-normal 0.02; convs Kaiming-normal (fan_out, ReLU); BatchNorm weight 1, bias 0.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["ConvStem", "GatedPool", "ViTEncoder", "init_weights"]


def init_weights(module: nn.Module) -> None:
    """Initialise a module tree as described in the module docstring (apply with ``model.apply``)."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv2d):
        nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, (nn.BatchNorm2d, nn.LayerNorm)):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.MultiheadAttention):
        if module.in_proj_weight is not None:
            nn.init.trunc_normal_(module.in_proj_weight, std=0.02)
        if module.in_proj_bias is not None:
            nn.init.zeros_(module.in_proj_bias)


def transformer(dim: int, depth: int, heads: int, ff: int) -> nn.TransformerEncoder:
    """Pre-norm TransformerEncoder (batch first, GELU, no dropout)."""
    if dim % heads:
        raise ValueError(f"transformer width {dim} is not divisible by heads {heads}")
    layer = nn.TransformerEncoderLayer(dim, heads, ff, dropout=0.0, activation="gelu",
                                       batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, depth, norm=nn.LayerNorm(dim), enable_nested_tensor=False)


class ConvStem(nn.Module):
    """(B, C, h, w) -> (B, dim, grid, grid): 3x3/2 conv-BN-ReLU stages, then a 1x1 conv to dim."""

    def __init__(self, cin: int, dim: int, in_size: int, grid: int = 8) -> None:
        super().__init__()
        stages = max(0, int(round(math.log2(max(in_size, 1) / grid))))
        layers: list[nn.Module] = []
        c, size = cin, in_size
        for i in range(stages):
            cout = dim if i == stages - 1 else max(dim // 2 ** (stages - 1 - i), cin)
            layers += [nn.Conv2d(c, cout, 3, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
            c, size = cout, (size + 1) // 2
        if size != grid:
            layers.append(nn.AdaptiveAvgPool2d(grid))
        layers.append(nn.Conv2d(c, dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class GatedPool(nn.Module):
    """Eq. 3: F_P = mean_tokens(F + sigmoid(FC(F)) * F); tokens (B, M, d) -> (B, d)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc = nn.Linear(dim, 1)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        gate = torch.sigmoid(self.fc(tokens))
        return (tokens + gate * tokens).mean(dim=1)


class ViTEncoder(nn.Module):
    """MFA map (B, C, h, w) -> global feature F_P (B, dim)."""

    def __init__(self, cin: int, in_size: int, dim: int, depth: int, heads: int,
                 mlp_ratio: float = 4.0, grid: int = 8) -> None:
        super().__init__()
        self.stem = ConvStem(cin, dim, in_size, grid)
        self.pos = nn.Parameter(torch.zeros(1, grid * grid, dim))
        self.blocks = transformer(dim, depth, heads, int(dim * mlp_ratio))
        self.pool = GatedPool(dim)
        self.dim = dim
        nn.init.trunc_normal_(self.pos, std=0.02)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        tok = self.stem(fmap).flatten(2).transpose(1, 2)  # (B, M, d)
        tok = self.blocks(tok + self.pos)
        return self.pool(tok)
