"""BEVDiffLoc model: MFA + ViT encoder, transformer denoiser, DDIM sampler, pose code, presets."""

from bevdiffloc_core.model.diffusion import DDIMScheduler, DDIMStepOutput
from bevdiffloc_core.model.network import BEVDiffLoc, count_parameters
from bevdiffloc_core.model.posecode import POSE_DIM, PoseCodec
from bevdiffloc_core.model.presets import PRESETS, ConfigError, ModelConfig, get_preset

__all__ = [
    "BEVDiffLoc",
    "ConfigError",
    "DDIMScheduler",
    "DDIMStepOutput",
    "ModelConfig",
    "POSE_DIM",
    "PRESETS",
    "PoseCodec",
    "count_parameters",
    "get_preset",
]
