"""BEVDiffLoc network: BEV image -> MFA (Eq. 2) -> ViT + gated pooling (Eq. 3) -> F_P; denoiser (Eq. 5)
trained with the eps-prediction L1 loss (Eq. 7) and sampled with DDIM (Eq. 6)."""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from bevdiffloc_core.model.denoiser import Denoiser, Guidance
from bevdiffloc_core.model.diffusion import DDIMScheduler
from bevdiffloc_core.model.mfa import MFA, ResNetTrunk, trunk_output_size
from bevdiffloc_core.model.presets import ModelConfig
from bevdiffloc_core.model.vit import FastEncoder, MeanPool, ViTEncoder, init_weights

__all__ = ["BEVDiffLoc", "count_parameters", "fold_batchnorm"]

INFERENCE_PRECISIONS = ("float32", "bfloat16")


def count_parameters(module: nn.Module) -> int:
    """Number of parameters of a module."""
    return sum(p.numel() for p in module.parameters())


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm2d into the Conv2d registered just before it (in place).

    Exact up to float rounding: y = gamma (W x + b - mu) / sqrt(var + eps) + beta is one conv with
    scaled weights and a bias. The folded BatchNorm becomes ``nn.Identity``; the module tree changes,
    so use it on an inference copy, never on a model that is trained or saved.
    """
    names = list(module._modules)
    if not names:
        return module
    for prev, name in zip([None, *names[:-1]], names, strict=True):
        child = module._modules[name]
        before = module._modules.get(prev) if prev is not None else None
        if isinstance(child, nn.BatchNorm2d) and isinstance(before, nn.Conv2d):
            module._modules[prev] = torch.nn.utils.fusion.fuse_conv_bn_eval(before, child)
            module._modules[name] = nn.Identity()
        elif child is not None:
            fold_batchnorm(child)
    return module


class BEVDiffLoc(nn.Module):
    """The full model. ``encode`` maps BEV images to per-frame features F_P; ``denoise`` is D_theta;
    ``loss`` is the training objective; ``sample`` runs the DDIM sampler over S samples per tuple."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        size = config.bev.size
        fsize = trunk_output_size(size, len(config.cnn_widths))
        trunk = ResNetTrunk(1, config.cnn_stem, config.cnn_widths, config.cnn_blocks)
        self.mfa = MFA(trunk, config.num_rotations, size, fsize)
        # the pooling stage MFA map -> F_P: the paper's ViT, or the plain mean (``config.pooling``)
        self.vit = (ViTEncoder(trunk.out_channels, fsize, config.vit_dim, config.vit_depth, config.vit_heads,
                               config.vit_mlp_ratio, config.vit_grid)
                    if config.pooling == "vit" else MeanPool(trunk.out_channels, config.feature_proj))
        self.denoiser = Denoiser(config.feature_dim, config.pose_dim, config.tuple_size, config.den_dim,
                                 config.den_layers, config.den_heads, config.den_ff, config.den_harmonics,
                                 config.den_time_dim, guide_k=config.guide_k,
                                 guide_probs=config.guide_cells + config.guide_headings)
        if config.guide_cells:
            self.cell_head = nn.Linear(config.feature_dim, config.guide_cells)
        if config.guide_headings:
            self.heading_head = nn.Linear(config.feature_dim, config.guide_headings)
        # the feature database of retrieval guidance (``set_database``): kept beside the weights, not in
        # the state dict, so adding entries needs no new config
        self.database = None
        self.db_codes: torch.Tensor | None = None
        self.scheduler = DDIMScheduler(config.num_train_timesteps, config.beta_start, config.beta_end)
        pos = self.vit.pos.detach().clone() if isinstance(self.vit, ViTEncoder) else None
        fpos = self.denoiser.frame_pos.detach().clone()
        self.apply(init_weights)
        with torch.no_grad():  # keep the trunc-normal init of the position embeddings
            if pos is not None:
                self.vit.pos.copy_(pos)
            self.denoiser.frame_pos.copy_(fpos)

    def inference_copy(self, precision: str = "float32", denoiser_precision: str | None = None) -> BEVDiffLoc:
        """A copy for fast inference: eval mode, BatchNorm folded into the convs, conv+ReLU(+residual
        add) fused into single oneDNN calls, channels-last convs, transformers with prepacked weights.

        precision "bfloat16": the CNN trunk (the bulk of the FLOPs, 8 rotations) runs with bfloat16
        weights (oneDNN/AMX on recent Xeons), and the matrix products of the ViT and denoiser
        transformers use prepacked bfloat16 weights (:class:`FastEncoder`; the denoiser's unless
        ``denoiser_precision`` is "float32"). Rotations, max, L2 normalisation, LayerNorms, residual
        streams, embeddings, heads and the DDIM arithmetic stay float32. Do not train or save the
        copy (its module tree differs from the checkpoint's).
        """
        denoiser_precision = precision if denoiser_precision is None else denoiser_precision
        for p in (precision, denoiser_precision):
            if p not in INFERENCE_PRECISIONS:
                raise ValueError(f"precision must be one of {INFERENCE_PRECISIONS}, got {p!r}")
        db, codes = self.database, self.db_codes
        self.database = self.db_codes = None  # shared with the copy (read-only), not copied
        try:
            m = copy.deepcopy(self).eval()
        finally:
            self.database, self.db_codes = db, codes
        m.database, m.db_codes = db, codes
        for p in m.parameters():
            p.requires_grad_(False)
        vit = isinstance(m.vit, ViTEncoder)
        fold_batchnorm(m.mfa.trunk)
        m.mfa.trunk.to(memory_format=torch.channels_last)
        if vit:
            fold_batchnorm(m.vit.stem)
            m.vit.stem.to(memory_format=torch.channels_last)
        m.mfa.trunk.fuse()
        dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}
        m.mfa.trunk.to(dtype[precision])
        if vit:
            m.vit.blocks = FastEncoder(m.vit.blocks, dtype[precision])
        m.denoiser.encoder = FastEncoder(m.denoiser.encoder, dtype[denoiser_precision])
        m.mfa.channels_last = True
        return m

    # ---- encoder -------------------------------------------------------------------------------
    def check_images(self, images: torch.Tensor) -> None:
        """Raise ValueError unless ``images`` is a (B, 1, H, W) batch of this model's BEV size."""
        size = self.config.bev.size
        if images.dim() != 4 or images.shape[1] != 1 or images.shape[-2:] != (size, size):
            raise ValueError(f"encode expects BEV images (B, 1, {size}, {size}) for preset "
                             f"{self.config.name!r}, got {tuple(images.shape)}")

    def encode(self, images: torch.Tensor, before=None) -> torch.Tensor:
        """BEV images (B, 1, H, W) in [0, 1] -> F_P (B, D). ``before(stage)``, when given, is called
        before each stage ("cnn", then "vit"): the estimator sets its threads there."""
        self.check_images(images)
        if before is not None:
            before("cnn")
        m = self.mfa(images)
        if before is not None:
            before("vit")
        return self.vit(m)

    # ---- guidance ------------------------------------------------------------------------------
    @property
    def guided(self) -> bool:
        """Whether the denoiser takes guidance (retrieval and/or classification)."""
        return bool(self.config.guide_k or self.config.guide_cells or self.config.guide_headings)

    def set_database(self, database, codec) -> None:
        """Attach the retrieval database (:class:`~bevdiffloc_core.database.FeatureDatabase`) and the
        pose codec its guidance codes are computed with; ``None`` detaches it."""
        if database is None:
            self.database, self.db_codes = None, None
            return
        if database.dim != self.config.feature_dim:
            raise ValueError(f"the feature database has features of width {database.dim}, this model's F_P "
                             f"has {self.config.feature_dim}: it was built by another encoder")
        if self.config.guide_k and len(database) < self.config.guide_k:
            raise ValueError(f"retrieval guidance with guide_k {self.config.guide_k} needs a database of at "
                             f"least that many entries, got {len(database)}")
        self.database, self.db_codes = database, database.codes(codec)

    def retrieve(self, features: torch.Tensor, k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest database entries of features (..., D) -> (similarities (..., k), indices (..., k)),
        best first; k = ``config.guide_k`` by default."""
        if self.database is None:
            raise ValueError("this model has no feature database attached: load it from a checkpoint "
                             "that holds one (the staged recipe writes it) or call set_database")
        return self.database.query(features, self.config.guide_k if k is None else int(k))

    def class_probs(self, features: torch.Tensor) -> torch.Tensor:
        """Cell and heading probabilities (..., C + H) of features (..., D) (classification guidance)."""
        parts = [torch.softmax(head(features.float()), dim=-1)
                 for head in (getattr(self, "cell_head", None), getattr(self, "heading_head", None))
                 if head is not None]
        return torch.cat(parts, dim=-1)

    def guidance(self, features: torch.Tensor, neighbours: tuple[torch.Tensor, torch.Tensor] | None = None
                 ) -> Guidance | None:
        """The denoiser's guidance for a batch of tuples' features (B, T, D) (None when unguided).
        neighbours: the frames' neighbours when already looked up (a frame in several tuples is
        looked up once): (similarities (B, T, >= guide_k), pose codes (B, T, >= guide_k, P)), best
        first; else :meth:`retrieve` finds them."""
        if not self.guided:
            return None
        g = Guidance()
        if self.config.guide_k:
            k = self.config.guide_k
            if neighbours is None:
                g.sims, idx = self.retrieve(features)
                g.codes = self.db_codes[idx]
            else:
                sims, codes = neighbours
                if sims.shape[-1] < k:
                    raise ValueError(f"guidance needs {k} neighbours a frame, got {sims.shape[-1]}")
                g.sims = sims[..., :k].to(features.device, torch.float32)
                g.codes = codes[..., :k, :].to(features.device, torch.float32)
        if self.config.guide_cells or self.config.guide_headings:
            g.probs = self.class_probs(features)
        return g

    # ---- denoiser ------------------------------------------------------------------------------
    def denoise(self, x_k: torch.Tensor, k: torch.Tensor, features: torch.Tensor,
                guide: Guidance | None = None) -> torch.Tensor:
        """D_theta (Eq. 5): x_k (B, T, P), k (B,) long, features (B, T, D) -> eps_hat (B, T, P)."""
        abar = self.scheduler.alphas_cumprod.to(x_k.device)[k].float() if self.config.guide_k else None
        return self.denoiser(x_k, k, features, guide, abar)

    def loss(self, features: torch.Tensor, x0: torch.Tensor, generator: torch.Generator | None = None,
             diff_weight: float | None = None, guide: Guidance | None = None) -> torch.Tensor:
        """Training loss (Eq. 7): k ~ U{0..K-1}, eps ~ N(0, I), x_k by Eq. 4, L1(eps_hat, eps)
        + diff_weight * L1 of consecutive-frame differences of eps_hat vs eps (reference's extra term;
        ``config.diff_loss_weight`` by default, 0 disables). features (B, T, D), x0 (B, T, P) pose codes.
        guide: the guidance of a guided model (default: computed from the features)."""
        if x0.dim() != 3 or x0.shape[:2] != features.shape[:2] or x0.shape[-1] != self.config.pose_dim:
            raise ValueError(f"loss expects features (B, T, D) and pose codes "
                             f"(B, T, {self.config.pose_dim}), "
                             f"got {tuple(features.shape)} and {tuple(x0.shape)}")
        b = x0.shape[0]
        dev = x0.device
        k = torch.randint(0, self.config.num_train_timesteps, (b,), generator=generator, device=dev)
        eps = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=dev)
        x_k = self.scheduler.add_noise(x0, eps, k)
        if guide is None and self.guided:
            guide = self.guidance(features)
        eps_hat = self.denoise(x_k, k, features, guide)
        loss = F.l1_loss(eps_hat, eps)
        w = self.config.diff_loss_weight if diff_weight is None else diff_weight
        if w > 0 and x0.shape[1] > 1:
            loss = loss + w * F.l1_loss(eps_hat.diff(dim=1), eps.diff(dim=1))
        return loss

    # ---- sampler -------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, features: torch.Tensor, num_samples: int = 8, steps: int = 10,
               generator: torch.Generator | None = None,
               clip_range: tuple[torch.Tensor, torch.Tensor] | None = None,
               noise: torch.Tensor | None = None,
               neighbours: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """DDIM sampling (Eq. 6, eta = 0, trailing steps) of S pose-code tuples per feature tuple.

        features (B, T, D) -> x_0 (B, S, T, P), the x_0 estimate of the last network call. All B x S
        chains go through the denoiser in one batch per step; the feature part of the tokens is
        computed once. Noise t_K ~ N(0, I) from ``generator`` (float32, on the features' device).
        clip_range: (lo, hi) per pose-code dimension, see :meth:`DDIMScheduler.step`.
        noise: optional t_K (B, S, T, P) to start from instead of drawing it from ``generator``.
        neighbours: the frames' database neighbours when already found (see :meth:`guidance`).
        """
        b, t, _ = features.shape
        s = int(num_samples)
        if s < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        sched = self.scheduler
        sched.set_timesteps(steps)
        guide = self.guidance(features, neighbours)
        cond = self.denoiser.condition(features, guide).repeat_interleave(s, dim=0)  # (B S, T, d)
        if guide is not None:
            guide = guide.repeat_interleave(s)  # with the per-neighbour inputs condition() computed
        if noise is not None:
            if tuple(noise.shape) != (b, s, t, self.config.pose_dim):
                raise ValueError(f"noise must be (B, S, T, P) = {(b, s, t, self.config.pose_dim)}, "
                                 f"got {tuple(noise.shape)}")
            x = noise.reshape(b * s, t, -1).to(device=features.device, dtype=torch.float32)
        else:
            x = torch.randn((b * s, t, self.config.pose_dim), generator=generator, device=features.device,
                            dtype=torch.float32)
        ks = sched.timesteps.tolist()
        step_emb = self.denoiser.step_embedding(torch.tensor(ks, device=features.device))  # (n, 1, d)
        for i, k in enumerate(ks):
            eps = self.denoiser.forward_cond(x, None, cond, step_emb=step_emb[i:i + 1], guide=guide,
                                             abar=sched.alpha_bar(k)).float()
            x = sched.step(eps, k, x, clip_range=clip_range).prev_sample
        return x.view(b, s, t, -1)
