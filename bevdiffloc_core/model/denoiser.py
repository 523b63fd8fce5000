"""Transformer denoiser D_theta(t_k, k, P) (paper Eq. 5).

One token per frame of the tuple (oldest -> newest): [harmonic embedding of the noisy pose code
t_k^i, sinusoidal step embedding of k -> MLP (F_D^k), global feature F_P^i, pivot flag] -> Linear
-> d; plus a learned per-frame position embedding (so the order of the frames is known beyond the
pivot flag); pre-norm TransformerEncoder; head Linear d -> 128, LayerNorm, ReLU, Linear -> P.
The pivot is the newest frame (last token), the frame whose pose is returned.

The input Linear over the concatenation is stored as a sum of per-part Linears (the same map):
the feature part does not change during sampling, so :meth:`condition` computes it once and
:meth:`forward_cond` reuses it at every DDIM step.

Guidance (optional, extra parts of the same token):
- classification guidance: place-cell and heading-bin probabilities of each frame (``guide_probs``
  numbers per frame) -> Linear, in the step-independent condition;
- retrieval guidance: the pose codes n_j and similarities s_j of the K nearest database entries of
  each frame. The static part [n_j, s_j] enters the condition; at every step the residuals
  r_j = t_k - sqrt(abar_k) n_j (what is left of t_k if x_0 were n_j) enter too. The head then also
  gives K selection logits w and a correction c: x0_hat = sum_j softmax(w)_j n_j + RESIDUAL_SCALE c
  and eps_hat = (t_k - sqrt(abar_k) x0_hat) / sqrt(1 - abar_k) (Eq. 4 solved for eps). Choosing a
  right neighbour is then exact, and the correction stays a bounded step in pose-code space at
  every noise level (an eps-space correction would be amplified 1 / sqrt(abar_k), 13x at k = 99).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from bevdiffloc_core.model.vit import transformer

__all__ = ["Denoiser", "Guidance", "harmonic_embedding", "timestep_embedding", "RESIDUAL_SCALE"]

# pose-code units per unit of the guided head's correction output (about 0.65 m at a 130 m position
# spread, about 0.3 degree of yaw): the selection does the coarse work, the correction the fine
RESIDUAL_SCALE = 0.005
POINTER_DIM = 64
CONSISTENCY_SCALE = 0.03  # pose-code units (about 4 m at a 130 m position spread)


@dataclass
class Guidance:
    """Per-frame guidance of a tuple: codes (B, T, K, P) and sims (B, T, K) of the K nearest database
    entries (retrieval), probs (B, T, C + H) cell and heading probabilities (classification)."""

    codes: torch.Tensor | None = None
    sims: torch.Tensor | None = None
    probs: torch.Tensor | None = None
    static: torch.Tensor | None = None  # the denoiser's per-neighbour inputs, set by its condition()

    def repeat_interleave(self, s: int) -> Guidance:
        """Each tuple's guidance repeated for its S samples (B S, ...)."""
        return Guidance(*(None if v is None else v.repeat_interleave(s, dim=0)
                          for v in (self.codes, self.sims, self.probs, self.static)))


def harmonic_embedding(x: torch.Tensor, n: int) -> torch.Tensor:
    """[x, sin(2^i x), cos(2^i x) for i < n] on the last dim: (..., P) -> (..., P (2n + 1))."""
    if n == 0:
        return x
    freqs = 2.0 ** torch.arange(n, dtype=x.dtype, device=x.device)
    xf = (x.unsqueeze(-1) * freqs).flatten(-2)
    return torch.cat([x, torch.sin(xf), torch.cos(xf)], dim=-1)


def timestep_embedding(k: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of step indices k (B,) -> (B, dim) (Transformer/DDPM style)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=k.device) / half)
    args = k.float().unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class Denoiser(nn.Module):
    """eps_hat = D(x_k (B, T, P), k (B,), F_P (B, T, D)) -> (B, T, P)."""

    def __init__(self, feature_dim: int, pose_dim: int = 4, tuple_size: int = 3, dim: int = 512,
                 layers: int = 8, heads: int = 4, ff: int = 1024, harmonics: int = 8,
                 time_dim: int = 128, guide_k: int = 0, guide_probs: int = 0) -> None:
        super().__init__()
        self.pose_dim, self.tuple_size = pose_dim, tuple_size
        self.harmonics, self.time_dim = harmonics, time_dim
        self.guide_k, self.guide_probs = int(guide_k), int(guide_probs)
        if self.guide_k:
            self.nbr_in = nn.Linear(self.guide_k * (pose_dim + 2), dim, bias=False)
            self.res_in = nn.Linear(self.guide_k * pose_dim, dim, bias=False)
            # pointer head: one score per neighbour from its own embedding and the frame's token
            self.nbr_embed = nn.Sequential(nn.Linear(2 * pose_dim + 2, POINTER_DIM), nn.ReLU(inplace=True),
                                           nn.Linear(POINTER_DIM, POINTER_DIM))
            self.query = nn.Linear(dim, POINTER_DIM)
        if self.guide_probs:
            self.prob_in = nn.Linear(self.guide_probs, dim, bias=False)
        self.pose_in = nn.Linear(pose_dim * (2 * harmonics + 1), dim)
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, time_dim), nn.SiLU(), nn.Linear(time_dim, time_dim))
        self.time_in = nn.Linear(time_dim, dim, bias=False)
        self.feat_in = nn.Linear(feature_dim, dim, bias=False)
        self.pivot_in = nn.Linear(1, dim, bias=False)
        self.frame_pos = nn.Parameter(torch.zeros(1, tuple_size, dim))
        self.encoder = transformer(dim, layers, heads, ff)
        self.head = nn.Sequential(nn.Linear(dim, 128), nn.LayerNorm(128), nn.ReLU(inplace=True),
                                  nn.Linear(128, pose_dim))
        nn.init.trunc_normal_(self.frame_pos, std=0.02)

    def condition(self, features: torch.Tensor, guide: Guidance | None = None) -> torch.Tensor:
        """Step-independent part of the tokens: features (B, T, D) (+ guidance) -> (B, T, d)."""
        if features.dim() != 3 or features.shape[1] != self.tuple_size:
            raise ValueError(f"denoiser features must be (B, {self.tuple_size}, D), "
                             f"got {tuple(features.shape)}")
        dtype = self.feat_in.weight.dtype
        features = features.to(dtype)
        flag = torch.zeros(1, self.tuple_size, 1, dtype=features.dtype, device=features.device)
        flag[:, -1] = 1.0  # pivot = newest frame
        cond = self.feat_in(features) + self.pivot_in(flag) + self.frame_pos
        if self.guide_k or self.guide_probs:
            if guide is None:
                raise ValueError("this denoiser is guided: pass the guidance (BEVDiffLoc.guidance)")
            if self.guide_k:
                # per-neighbour inputs, fixed over the DDIM steps: computed once here
                guide.static = self._static(guide.codes, guide.sims)
                cond = cond + self.nbr_in(guide.static.flatten(-2).to(dtype))
            if self.guide_probs:
                cond = cond + self.prob_in(guide.probs.to(dtype))
        return cond

    @staticmethod
    def consistency(codes: torch.Tensor) -> torch.Tensor:
        """How well each neighbour agrees with the other frames' neighbours: codes (B, T, K, P) ->
        (B, T, K), the mean over the other frames of the distance (x, y code units / CONSISTENCY_SCALE,
        capped at 10) to their nearest neighbour. A right place is one where every frame's
        neighbours gather (the tuple spans a few metres)."""
        xy = codes[..., :2].float()
        b, t, k, _ = xy.shape
        d = torch.cdist(xy.reshape(b, t * k, 2), xy.reshape(b, t * k, 2)).view(b, t, k, t, k).amin(-1)
        other = ~torch.eye(t, dtype=torch.bool, device=codes.device)  # (T, T')
        d = (d * other[None, :, None, :]).sum(-1) / max(t - 1, 1)
        return (d / CONSISTENCY_SCALE).clamp_max(10.0)

    def _static(self, codes: torch.Tensor, sims: torch.Tensor) -> torch.Tensor:
        """Per-neighbour static inputs (B, T, K, P + 2): code, similarity, consistency."""
        cons = self.consistency(codes).unsqueeze(-1)
        return torch.cat([codes.float(), sims.float().unsqueeze(-1), cons], -1)

    def step_embedding(self, k: torch.Tensor) -> torch.Tensor:
        """F_D^k: (B,) long -> (B, 1, d)."""
        emb = timestep_embedding(k, self.time_dim).to(self.time_in.weight.dtype)
        return self.time_in(self.time_mlp(emb)).unsqueeze(1)

    def forward_cond(self, x_k: torch.Tensor, k: torch.Tensor | None, cond: torch.Tensor,
                     step_emb: torch.Tensor | None = None, guide: Guidance | None = None,
                     abar: torch.Tensor | float | None = None) -> torch.Tensor:
        """Denoise with a precomputed :meth:`condition` (B, T, d); k (B,) or (1,) (broadcast), or
        its precomputed :meth:`step_embedding` ``step_emb`` (B or 1, 1, d) with k None.
        Retrieval guidance: the guidance (neighbours' codes (B, T, K, P) and similarities) and abar_k
        (a float or (B,) tensor)."""
        dtype = self.pose_in.weight.dtype  # harmonics in float32 even for bfloat16 weights
        emb = harmonic_embedding(x_k.float(), self.harmonics).to(dtype)
        if step_emb is None:
            step_emb = self.step_embedding(k)
        tok = self.pose_in(emb) + cond + step_emb
        if not self.guide_k:
            return self.head(self.encoder(tok))
        if guide is None or guide.codes is None or abar is None:
            raise ValueError("a retrieval-guided denoiser needs the neighbours' codes and abar_k")
        codes = guide.codes
        ab = torch.as_tensor(abar, dtype=torch.float32, device=x_k.device)
        ab = ab.view(-1, 1, 1, 1) if ab.dim() else ab
        res = x_k.float().unsqueeze(2) - ab.sqrt() * codes.float()  # (B, T, K, P)
        tok = tok + self.res_in(res.flatten(-2).to(dtype))
        h = self.encoder(tok)
        out = self.head(h).float()
        static = guide.static if guide.static is not None else self._static(codes, guide.sims)
        nb = self.nbr_embed(torch.cat([static, res], -1).to(dtype))
        logits = (self.query(h).unsqueeze(-2) * nb).sum(-1).float() / POINTER_DIM ** 0.5  # (B, T, K)
        w = torch.softmax(logits, dim=-1).unsqueeze(-1)
        x0 = (w * codes.float()).sum(-2) + RESIDUAL_SCALE * out
        ab = ab.squeeze(-1) if ab.dim() else ab
        return (x_k.float() - ab.sqrt() * x0) / (1.0 - ab).clamp_min(1e-8).sqrt()

    def forward(self, x_k: torch.Tensor, k: torch.Tensor, features: torch.Tensor,
                guide: Guidance | None = None, abar: torch.Tensor | None = None) -> torch.Tensor:
        return self.forward_cond(x_k, k, self.condition(features, guide), guide=guide, abar=abar)
