"""Model configuration (typed, validated) and the two presets, ``paper`` and ``small``.

Both presets build the same modules (BEV -> MFA(CNN) -> conv-stem ViT + gated pooling -> transformer
denoiser + DDIM); only widths, depths and the BEV resolution differ.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

from bevdiffloc_core.bev import BEVConfig

__all__ = ["ModelConfig", "get_preset", "PRESETS", "ConfigError", "GUIDANCE_FIELDS", "OPTIONAL_FIELDS",
           "POOLINGS"]

GUIDANCE_FIELDS = frozenset({"guide_k", "guide_cells", "guide_headings"})
#: fields added after the first checkpoints: a config without them takes their defaults
OPTIONAL_FIELDS = GUIDANCE_FIELDS | {"pooling", "feature_proj"}
POOLINGS = ("vit", "mean")


class ConfigError(ValueError):
    """A model configuration that cannot be built (message names the field and the fix)."""


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a :class:`~bevdiffloc_core.model.network.BEVDiffLoc`.

    bev: BEV image parameters (size = 2 half_size / resolution pixels).
    num_rotations: N_R of MFA (Eq. 2); 1 = plain CNN (ablation).
    cnn_*: ResNet trunk (stem channels, per-layer widths and block counts; layer 1 stride 1, others 2).
    vit_*: token width d, depth, heads, MLP ratio, token grid side (grid^2 tokens).
    pooling: how the MFA map becomes F_P: "vit" (the paper's ViT with gated pooling, D = vit_dim) or
    "mean" (the mean of the MFA map over locations, D = cnn_widths[-1]; the plain CNN of REFERENCE
    §12b, whose pooled feature measured the best lookup; the vit_* fields are then unused).
    feature_proj: with ``pooling: mean``, > 0 projects the pooled feature onto this many dimensions
    by a learned linear layer, trained with the encoder (D = feature_proj: a smaller database key
    from a wide CNN); 0 = none.
    den_*: denoiser width, layers, heads, feed-forward width, harmonic frequencies, step-embedding width.
    num_train_timesteps, beta_start, beta_end: diffusion schedule (K, linear beta range, Eq. 4).
    tuple_size: frames per tuple T (past only, oldest -> newest); pose_dim: P = 4 (PoseCodec).
    diff_loss_weight: weight of the L1 loss on consecutive-frame differences of eps (0 disables).
    guide_k: retrieval guidance, the K nearest entries of the feature database per frame (0 = off);
    the database itself travels beside the weights (``BEVDiffLoc.set_database``).
    guide_cells, guide_headings: classification guidance, the probabilities of place cells and
    heading bins predicted from F_P by heads inside the model (0 = off).
    """

    bev: BEVConfig = field(default_factory=BEVConfig)
    num_rotations: int = 8
    cnn_stem: int = 64
    cnn_widths: tuple[int, ...] = (64, 128)
    cnn_blocks: tuple[int, ...] = (3, 4)
    vit_dim: int = 384
    vit_depth: int = 12
    vit_heads: int = 6
    vit_mlp_ratio: float = 4.0
    vit_grid: int = 8
    pooling: str = "vit"
    feature_proj: int = 0
    den_dim: int = 512
    den_layers: int = 8
    den_heads: int = 4
    den_ff: int = 1024
    den_harmonics: int = 8
    den_time_dim: int = 128
    num_train_timesteps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 0.1
    tuple_size: int = 3
    pose_dim: int = 4
    diff_loss_weight: float = 1.0
    guide_k: int = 0
    guide_cells: int = 0
    guide_headings: int = 0
    name: str = "custom"

    def __post_init__(self) -> None:
        object.__setattr__(self, "cnn_widths", tuple(int(v) for v in self.cnn_widths))
        object.__setattr__(self, "cnn_blocks", tuple(int(v) for v in self.cnn_blocks))
        if not isinstance(self.bev, BEVConfig):
            raise ConfigError(f"ModelConfig.bev must be a BEVConfig, got {type(self.bev).__name__}")
        if len(self.cnn_widths) != len(self.cnn_blocks) or not self.cnn_widths:
            raise ConfigError(f"cnn_widths {self.cnn_widths} and cnn_blocks {self.cnn_blocks} must have "
                              f"the same non-zero length")
        for name in ("num_rotations", "cnn_stem", "vit_dim", "vit_depth", "vit_heads", "vit_grid",
                     "den_dim", "den_layers", "den_heads", "den_ff", "den_time_dim", "num_train_timesteps",
                     "tuple_size"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.pooling not in POOLINGS:
            raise ConfigError(f"ModelConfig.pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.feature_proj and (self.pooling != "mean" or not 0 < self.feature_proj < self.cnn_widths[-1]):
            raise ConfigError(f"ModelConfig.feature_proj {self.feature_proj}: a projection needs pooling "
                              f"'mean' and fewer dimensions than the CNN's last width {self.cnn_widths[-1]} "
                              "(the ViT's width is vit_dim); 0 = none")
        if self.vit_dim % self.vit_heads:
            raise ConfigError(f"vit_dim {self.vit_dim} must be divisible by vit_heads {self.vit_heads}")
        if self.den_dim % self.den_heads:
            raise ConfigError(f"den_dim {self.den_dim} must be divisible by den_heads {self.den_heads}")
        if self.pose_dim != 4:
            raise ConfigError(f"pose_dim must be 4 ([x, y, cos yaw, sin yaw]), got {self.pose_dim}")
        if not 0.0 < self.beta_start <= self.beta_end < 1.0:
            raise ConfigError(f"need 0 < beta_start <= beta_end < 1, got {self.beta_start}, {self.beta_end}")
        for name in ("guide_k", "guide_cells", "guide_headings"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"ModelConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.diff_loss_weight < 0:
            raise ConfigError(f"diff_loss_weight must be >= 0, got {self.diff_loss_weight}")

    @property
    def feature_dim(self) -> int:
        """D, the width of the per-frame global feature F_P."""
        if self.feature_proj:
            return self.feature_proj
        return self.vit_dim if self.pooling == "vit" else self.cnn_widths[-1]

    def to_dict(self) -> dict:
        """Plain dict (lists, numbers, strings; nested ``bev`` dict), safe for ``weights_only`` loading."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["bev"] = dataclasses.asdict(self.bev)
        d["cnn_widths"] = list(self.cnn_widths)
        d["cnn_blocks"] = list(self.cnn_blocks)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise :class:`ConfigError` naming them."""
        if not isinstance(d, dict):
            raise ConfigError(f"model config must be a dict, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        # guidance fields, pooling and feature_proj came later: a config without them is an unguided ViT
        # model without a projection
        unknown, missing = sorted(set(d) - names), sorted(names - set(d) - OPTIONAL_FIELDS)
        if unknown or missing:
            raise ConfigError(f"model config keys do not match this version: unknown {unknown}, "
                              f"missing {missing}")
        bev = d["bev"]
        if not isinstance(bev, dict):
            raise ConfigError(f"model config 'bev' must be a dict, got {type(bev).__name__}")
        bev_names = {f.name for f in fields(BEVConfig)}
        if set(bev) != bev_names:
            raise ConfigError(f"model config 'bev' keys do not match BEVConfig: unknown "
                              f"{sorted(set(bev) - bev_names)}, missing {sorted(bev_names - set(bev))}")
        try:
            return cls(**{**d, "bev": BEVConfig(**bev)})
        except (TypeError, ValueError) as e:
            raise ConfigError(f"invalid model config: {e}") from e

    def replace(self, **changes) -> ModelConfig:
        """Copy with some fields changed (e.g. ``num_rotations=1`` for the no-MFA ablation)."""
        return dataclasses.replace(self, **changes)


def _paper() -> ModelConfig:
    """The paper's sizes: 250 x 250 BEV (0.4 m), ResNet-34 stem+layer1+layer2 -> [128, 32, 32],
    ViT-S (d 384, depth 12, 6 heads), denoiser d 512, 8 layers, 4 heads, FF 1024 (about 41 M params)."""
    return ModelConfig(bev=BEVConfig(half_size=50.0, resolution=0.4, leaf=0.4, saturation=10), name="paper")


def _small() -> ModelConfig:
    """CPU-trainable: 126 x 126 BEV, narrow CNN -> [32, 16, 16], ViT d 192 depth 4, denoiser d 256 x 4
    layers (about 3.5 M params).

    BEV: 0.8 m pixels and 0.8 m voxels over +-50.4 m. An even size keeps the sensor origin on the
    corner of the four centre pixels and the voxels nested in the pixels, so rotating a cloud by 90
    degrees rotates its image exactly (125 x 125 at 0.8 m would need 0.4 m voxels, and then flat
    ground fills 4 voxels per pixel and survives the "counts <= 1 -> 0" rule). Saturation 5 voxels
    of 0.8 m = the paper's 10 voxels of 0.4 m (4 m of column height)."""
    return ModelConfig(
        bev=BEVConfig(half_size=50.4, resolution=0.8, leaf=0.8, saturation=5),
        cnn_stem=16, cnn_widths=(16, 32), cnn_blocks=(1, 1),
        vit_dim=192, vit_depth=4, vit_heads=4, vit_mlp_ratio=2.0,
        den_dim=256, den_layers=4, den_heads=4, den_ff=512, den_time_dim=64,
        name="small",
    )


PRESETS = {"paper": _paper, "small": _small}


def get_preset(name: str, **overrides) -> ModelConfig:
    """``get_preset("paper" | "small", **field_overrides) -> ModelConfig``."""
    if name not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[name]()
    return cfg.replace(**overrides) if overrides else cfg
