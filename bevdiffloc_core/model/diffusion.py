"""Diffusion schedule and DDIM sampler for poses (paper Eq. 4 and Eq. 6), no network inside.

Symbols (paper -> code), with 0-based step indices k = 0 .. K-1 (paper's k = 1 .. K):
  beta_k      -> ``betas[k]`` (linear from ``beta_start`` to ``beta_end``)
  alpha_k     -> 1 - betas[k]
  abar_k      -> ``alphas_cumprod[k]`` = prod_{i <= k} alpha_i
  t_k         -> ``sample`` (noisy pose code), t_0 -> ``original`` (clean pose code)
  D_theta     -> ``model_output`` (predicted noise epsilon)

Inference uses "trailing" timesteps: for K = 100 and 10 steps, k = 99, 89, ..., 9; every update
goes to the next listed k and the last one to abar = 1, so the sampler returns x_0 predicted by
the last network call (the reference implementation returns the estimate of the step before).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["DDIMScheduler", "DDIMStepOutput"]


@dataclass
class DDIMStepOutput:
    """Result of :meth:`DDIMScheduler.step`: t_{k-1} and the x_0 estimate of this step."""

    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor


class DDIMScheduler:
    """Linear-beta schedule, forward noising (Eq. 4) and the DDIM update (Eq. 6).

    Args:
        num_train_timesteps: K (100 in the paper's setting).
        beta_start, beta_end: linear beta range (1e-4 .. 0.1 as in the reference).
    """

    def __init__(self, num_train_timesteps: int = 100, beta_start: float = 1e-4,
                 beta_end: float = 0.1) -> None:
        if num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
        if not 0.0 < beta_start <= beta_end < 1.0:
            raise ValueError(f"need 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
        self.num_train_timesteps = int(num_train_timesteps)
        self.betas = torch.linspace(beta_start, beta_end, self.num_train_timesteps, dtype=torch.float64)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)
        self.timesteps = torch.arange(self.num_train_timesteps - 1, -1, -1)
        self._prev: dict[int, int] = {}
        self.set_timesteps(self.num_train_timesteps)

    def set_timesteps(self, num_inference_steps: int) -> torch.Tensor:
        """Trailing timesteps: round(arange(K, 0, -K/n)) - 1, e.g. 99, 89, ..., 9 for K=100, n=10."""
        n, k = int(num_inference_steps), self.num_train_timesteps
        if not 1 <= n <= k:
            raise ValueError(f"num_inference_steps must be in [1, {k}], got {num_inference_steps}")
        ts = torch.round(torch.arange(k, 0, -k / n, dtype=torch.float64)).long() - 1
        self.timesteps = ts
        self._prev = {int(t): (int(ts[i + 1]) if i + 1 < len(ts) else -1) for i, t in enumerate(ts)}
        return ts

    def alpha_bar(self, timestep: int) -> float:
        """abar_k for k >= 0; abar = 1 for k = -1 (the clean end of the chain)."""
        return 1.0 if timestep < 0 else float(self.alphas_cumprod[timestep])

    def prev_timestep(self, timestep: int) -> int:
        """Next (smaller) k in the current inference schedule, -1 after the last."""
        t = int(timestep)
        if t not in self._prev:
            raise ValueError(f"timestep {t} is not in the inference schedule {self.timesteps.tolist()}; "
                             f"call set_timesteps first")
        return self._prev[t]

    def add_noise(self, original: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """Eq. 4: t_k = sqrt(abar_k) t_0 + sqrt(1 - abar_k) eps.

        original, noise (B, ...); timesteps (B,) long in [0, K-1]. Returns (B, ...), dtype of original.
        """
        ab = self.alphas_cumprod.to(original.device)[timesteps.to(original.device)]
        ab = ab.view(-1, *([1] * (original.dim() - 1)))
        return (ab.sqrt() * original.double() + (1 - ab).sqrt() * noise.double()).to(original.dtype)

    def step(self, model_output: torch.Tensor, timestep: int, sample: torch.Tensor, eta: float = 0.0,
             generator: torch.Generator | None = None,
             clip_range: tuple[torch.Tensor, torch.Tensor] | None = None) -> DDIMStepOutput:
        """Eq. 6 DDIM update from k to the next scheduled k' (abar_{k'} = 1 after the last step).

        x0_hat = (t_k - sqrt(1 - abar_k) eps_hat) / sqrt(abar_k)
        t_{k'} = sqrt(abar_{k'}) x0_hat + sqrt(1 - abar_{k'} - sigma^2) eps_hat + sigma z
        with sigma = eta sqrt((1 - abar_{k'}) / (1 - abar_k)) sqrt(1 - abar_k / abar_{k'}) (eta = 0:
        deterministic, the paper's Eq. 6). model_output, sample: same shape; timestep: a scheduled k.

        clip_range: optional (lo, hi), broadcastable to the sample's last dimension: x0_hat is clamped
        to the support of the data (diffusers' ``clip_sample``; for poses: the trained area and
        cos/sin in [-1, 1]) and eps_hat recomputed from the clamped x0_hat, so the update stays
        consistent. At the top of the chain sqrt(abar_k) is small (0.075 at k = 99) and an eps error
        of e moves x0_hat by e / 0.075; clamping keeps such early estimates inside the map. None:
        the plain Eq. 6 update.
        """
        t = int(timestep)
        ab_t = self.alpha_bar(t)
        ab_p = self.alpha_bar(self.prev_timestep(t))
        x0 = (sample - (1.0 - ab_t) ** 0.5 * model_output) / ab_t ** 0.5
        if clip_range is not None:
            lo, hi = (torch.as_tensor(v, dtype=x0.dtype, device=x0.device) for v in clip_range)
            x0 = torch.maximum(torch.minimum(x0, hi), lo)
            if ab_t < 1.0:
                model_output = (sample - ab_t ** 0.5 * x0) / (1.0 - ab_t) ** 0.5
        sigma = 0.0
        if eta > 0.0:
            sigma = eta * ((1 - ab_p) / (1 - ab_t) * (1 - ab_t / ab_p)) ** 0.5
        prev = ab_p ** 0.5 * x0 + max(1.0 - ab_p - sigma ** 2, 0.0) ** 0.5 * model_output
        if sigma > 0.0:
            z = torch.randn(sample.shape, generator=generator, dtype=sample.dtype, device=sample.device)
            prev = prev + sigma * z
        return DDIMStepOutput(prev_sample=prev, pred_original_sample=x0)
