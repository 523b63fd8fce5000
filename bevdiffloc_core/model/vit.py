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

__all__ = ["ConvStem", "FastEncoder", "GatedPool", "MeanPool", "PackedLinear", "ViTEncoder", "init_weights",
           "transformer"]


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


class MeanPool(nn.Module):
    """MFA map (B, C, h, w) -> F_P (B, C): the mean over locations (``pooling: mean``, no ViT); with
    ``dims`` > 0, that mean projected by a learned linear layer onto ``dims`` (``feature_proj``)."""

    def __init__(self, channels: int = 0, dims: int = 0) -> None:
        super().__init__()
        self.proj = nn.Linear(channels, dims) if dims else None

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        f = fmap.mean(dim=(2, 3))
        return self.proj(f) if self.proj is not None else f


class PackedLinear(nn.Module):
    """Inference-only linear layer in ``dtype``; bfloat16 weights are prepacked once for oneDNN.

    ``torch.ops.mkldnn._linear_pointwise`` on a prepacked weight avoids re-laying the weight out on
    every call (about 2x faster than ``F.linear`` in bfloat16 for the small token counts here) and
    fuses GELU. Falls back to ``F.linear`` where oneDNN bfloat16 is unavailable. Input (..., in)
    any float dtype; output (..., out) in ``dtype``.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, dtype: torch.dtype,
                 batch_hint: int = 64) -> None:
        super().__init__()
        self.dtype = dtype
        self.weight = weight.detach().to(dtype).contiguous()
        self.bias = None if bias is None else bias.detach().to(dtype).contiguous()
        self.packed = self.mkl = None
        self.batch_hint = int(batch_hint)
        if self.weight.device.type == "cpu":
            try:
                if dtype == torch.bfloat16:
                    self.packed = torch.ops.mkldnn._reorder_linear_weight(self.weight, self.batch_hint)
                elif dtype == torch.float32 and torch.backends.mkl.is_available():
                    self.mkl = torch.ops.mkl._mkl_reorder_linear_weight(self.weight, self.batch_hint)
            except (RuntimeError, AttributeError):
                self.packed = self.mkl = None

    def forward(self, x: torch.Tensor, gelu: bool = False) -> torch.Tensor:
        x = x.to(self.dtype)
        if self.mkl is not None:
            shape = x.shape
            y = torch.ops.mkl._mkl_linear(x.reshape(-1, shape[-1]), self.mkl, self.weight, self.bias,
                                          self.batch_hint)
            y = y.view(*shape[:-1], y.shape[-1])
            return torch.nn.functional.gelu(y) if gelu else y
        if self.packed is not None:
            shape = x.shape
            y = torch.ops.mkldnn._linear_pointwise(x.reshape(-1, shape[-1]), self.packed, self.bias,
                                                   "gelu" if gelu else "none", [], "none" if gelu else "")
            return y.view(*shape[:-1], y.shape[-1])
        y = torch.nn.functional.linear(x, self.weight, self.bias)
        return torch.nn.functional.gelu(y) if gelu else y


class FastEncoderLayer(nn.Module):
    """Inference form of a pre-norm ``nn.TransformerEncoderLayer`` (GELU) with :class:`PackedLinear`s.

    Same function: x += MHA(LN1(x)); x += FF(LN2(x)). The residual stream and LayerNorms stay
    float32; only the matrix products run in ``dtype``.
    """

    def __init__(self, layer: nn.TransformerEncoderLayer, dtype: torch.dtype) -> None:
        super().__init__()
        if not layer.norm_first:
            raise ValueError("FastEncoderLayer supports pre-norm layers only (norm_first=True)")
        attn = layer.self_attn
        self.heads = attn.num_heads
        self.norm1, self.norm2 = layer.norm1, layer.norm2
        self.qkv = PackedLinear(attn.in_proj_weight, attn.in_proj_bias, dtype)
        self.out = PackedLinear(attn.out_proj.weight, attn.out_proj.bias, dtype)
        self.ff1 = PackedLinear(layer.linear1.weight, layer.linear1.bias, dtype)
        self.ff2 = PackedLinear(layer.linear2.weight, layer.linear2.bias, dtype)

    # Sequences up to this length attend in float32 even with bfloat16 weights: for the denoiser's
    # 3-token tuples oneDNN's float32 attention kernel is 2-4x faster than its bfloat16 one (measured
    # on AVX512/AMX), while for the ViT's 64 tokens bfloat16 is faster.
    FLOAT32_ATTENTION_MAX_TOKENS = 16

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(self.norm1(x))
        if n <= self.FLOAT32_ATTENTION_MAX_TOKENS:
            qkv = qkv.float()
        qkv = qkv.view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = torch.nn.functional.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        x = x + self.out(a.transpose(1, 2).reshape(b, n, d)).float()
        return x + self.ff2(self.ff1(self.norm2(x), gelu=True)).float()


class FastEncoder(nn.Module):
    """Inference form of :func:`transformer` (layers + final LayerNorm), float32 in and out."""

    def __init__(self, encoder: nn.TransformerEncoder, dtype: torch.dtype) -> None:
        super().__init__()
        self.layers = nn.ModuleList(FastEncoderLayer(layer, dtype) for layer in encoder.layers)
        self.norm = encoder.norm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float()
        for layer in self.layers:
            x = layer(x)
        return self.norm(x) if self.norm is not None else x
