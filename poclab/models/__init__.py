"""The models of POC-SLT: the Patch-VAE, the SDF-Latent-Transformer, tile masks and their configurations.

This layer needs torch; ``import poclab`` alone does not import it.
"""

from poclab.models.autoregressive import AutoregressiveTransformer
from poclab.models.config import ConfigError, ModelConfig, PRESETS, PVAEConfig, SLTConfig
from poclab.models.distributions import DiagonalGaussian
from poclab.models.grid_codes import decode_grid, encode_grid, reconstruct_grid
from poclab.models.masks import (
    STRATEGIES,
    STRATEGY_PROBABILITIES,
    TASKS,
    apply_known_empty,
    draw_strategy,
    sample_training_mask,
    sample_training_masks,
    strategy_mask,
    surface_tiles,
    task_mask,
)
from poclab.models.positional import sinusoidal_encoding_3d
from poclab.models.pvae import PVAE, latents_from_tokens, pvae_loss, tokens_from_latents
from poclab.models.slt import SLT, slt_loss

__all__ = [
    "AutoregressiveTransformer",
    "ConfigError",
    "DiagonalGaussian",
    "ModelConfig",
    "PRESETS",
    "PVAE",
    "PVAEConfig",
    "SLT",
    "SLTConfig",
    "STRATEGIES",
    "STRATEGY_PROBABILITIES",
    "TASKS",
    "apply_known_empty",
    "decode_grid",
    "draw_strategy",
    "encode_grid",
    "latents_from_tokens",
    "pvae_loss",
    "reconstruct_grid",
    "sample_training_mask",
    "sample_training_masks",
    "sinusoidal_encoding_3d",
    "slt_loss",
    "strategy_mask",
    "surface_tiles",
    "task_mask",
    "tokens_from_latents",
]
