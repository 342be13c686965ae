"""An optional extra term for SLT training: the predicted tokens of masked surface tiles, decoded by the frozen
P-VAE decoder and compared with the ground-truth SDF (not part of the paper, whose loss is the latent L1 alone,
Eqs. 1 and 2).

Why: an L1 regression of latents predicts, where a thin wall may or may not be, a compromise between the two codes,
and that decodes to an SDF just above zero: no surface. The latent loss cannot see this (the compromise is close
to both codes), while an SDF loss sees every voxel that should be inside and is not. Inside voxels weigh
``1 + inside_weight`` so that leaving out a part costs more than a slightly thick one.

Units: tiles are tile-normalized SDF values (:func:`poclab.geometry.tile_sampling.normalize_grid_tiles`), the
P-VAE's input and output space, and the ground truth is clipped to the P-VAE's clamp as its decoder's output is.
"""

from __future__ import annotations

import numpy as np
import torch

from poclab.errors import ConfigError
from poclab.models.pvae import PVAE, latents_from_tokens


def pick_surface_tiles(mask: torch.Tensor, has_surface: torch.Tensor, per_shape: int,
                       rng: np.random.Generator) -> torch.Tensor:
    """Up to ``per_shape`` masked tiles holding ground-truth surface per example, drawn without replacement.

    mask, has_surface [B, T] bool -> (K, 2) long tensor of (example, tile) pairs, K <= B * per_shape.
    """
    if per_shape <= 0:
        raise ConfigError(f"per_shape must be positive, got {per_shape}")
    picks = []
    for b, row in enumerate((mask & has_surface).numpy()):
        tiles = np.flatnonzero(row)
        for t in rng.permutation(tiles)[:per_shape]:
            picks.append((b, int(t)))
    return torch.tensor(picks, dtype=torch.long).reshape(-1, 2)


def decoded_sdf_loss(pvae: PVAE, pred: torch.Tensor, target_tiles: torch.Tensor, picks: torch.Tensor,
                     inside_weight: float) -> torch.Tensor:
    """Weighted L1 between the decoded predictions and the ground truth at ``picks``; a scalar (0 with no picks).

    pred [B, T, D] predicted tokens (gradients flow back into them, not into the decoder, which must be frozen and
    in eval mode); target_tiles [B, T, p, p, p] tile-normalized ground truth; picks (K, 2) (example, tile) pairs.
    The weight of a voxel is 1 + inside_weight where the ground truth is inside (< 0), else 1; the mean is over
    the K * p^3 voxels.
    """
    if len(picks) == 0:
        return pred.sum() * 0.0  # keeps the graph (and DDP's view of it) the same whatever the masks
    tokens = pred[picks[:, 0], picks[:, 1]]  # [K, D]
    latents = latents_from_tokens(tokens, pvae.config.latent_channels)  # [K, C, 2, 2, 2]
    decoded = pvae.decode(latents.contiguous(memory_format=pvae.memory_format))[:, 0]  # [K, p, p, p]
    target = pvae.clip(target_tiles[picks[:, 0], picks[:, 1]])  # [K, p, p, p]
    weight = 1.0 + inside_weight * (target < 0).to(decoded.dtype)
    return (weight * (decoded - target).abs()).mean()
