"""The SDF-Latent-Transformer: completes a grid of tile tokens in one forward pass (paper section 3.2, Figure 2 right).

:meth:`SLT.forward` reads as the paper's pipeline:

1. tokens at masked positions (mask = True = unknown, as in MAE) are replaced by one trainable mask token before
   anything else touches them, so the content under the mask cannot leak into the output;
2. a linear map of each token (D -> D) is concatenated with the fixed 3D sinusoidal encoding of its tile
   coordinates (D channels) and mapped down to the model width (2D -> width);
3. a standard TransformerEncoder (pre-LayerNorm, see :class:`~poclab.models.config.SLTConfig`) and a final LayerNorm;
4. a linear map back to token size (width -> D) predicts every token, masked or not.

Unlike MAE, whose encoder sees only the visible patches, the mask tokens go through the whole encoder here, as in
BERT and SimMIM. The loss, :func:`slt_loss`, weighs the masked and the given tokens by their shares (paper
section 3.2, Eqs. 1 and 2).

Tokens are the flattened P-VAE posterior means, [C, 2, 2, 2] -> C * 8 numbers, in the row-major [x, y, z] tile
order of :func:`poclab.geometry.tiles.tile_coords` (``docs/conventions.md``).
"""

from __future__ import annotations

import torch
from torch import nn

from poclab.errors import MaskError
from poclab.geometry.tiles import tile_coords
from poclab.models.config import SLTConfig
from poclab.models.positional import sinusoidal_encoding_3d


class TokenEmbedding(nn.Module):
    """Token map concatenated with the 3D positional encoding, mapped to the width: [B, T, D] -> [B, T, width].

    Shared by the SLT and the autoregressive baseline so that both see their input the same way.
    """

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        d = config.token_dim
        self.token = nn.Linear(d, d)
        # fixed, not learned, and rebuilt from the config: no need to store it in checkpoints
        self.register_buffer(
            "position", sinusoidal_encoding_3d(tile_coords(config.tiles_per_axis), d), persistent=False
        )  # [T, D]
        self.down = nn.Linear(2 * d, config.width)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, t, _ = tokens.shape
        position = self.position[:t].expand(b, t, -1)  # [B, T, D]
        return self.down(torch.cat([self.token(tokens), position], dim=-1))  # [B, T, width]


def transformer_stack(config: SLTConfig) -> nn.TransformerEncoder:
    """``config.layers`` standard encoder layers (batch first) of the configured width, heads and feed-forward size."""
    layer = nn.TransformerEncoderLayer(
        d_model=config.width,
        nhead=config.heads,
        dim_feedforward=config.ff_dim,
        dropout=config.dropout,
        batch_first=True,
        norm_first=config.norm_first,
    )
    # nested tensors only help with padding masks, which tile grids never have
    return nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)


class SLT(nn.Module):
    """SDF-Latent-Transformer: (tokens [B, T, D], mask [B, T] bool, True = unknown) -> predicted tokens [B, T, D]."""

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        self.config = config
        self.mask_token = nn.Parameter(torch.zeros(config.token_dim))
        nn.init.normal_(self.mask_token, std=0.02)
        self.embed = TokenEmbedding(config)
        self.blocks = transformer_stack(config)
        self.norm = nn.LayerNorm(config.width)
        self.up = nn.Linear(config.width, config.token_dim)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        check_tokens_and_mask(tokens, mask, self.config)
        x = torch.where(mask[..., None], self.mask_token, tokens)  # [B, T, D]; masked content is gone from here on
        x = self.embed(x)  # [B, T, width]
        x = self.norm(self.blocks(x))  # [B, T, width]
        return self.up(x)  # [B, T, D]


def check_tokens_and_mask(tokens: torch.Tensor, mask: torch.Tensor, config: SLTConfig) -> None:
    """Raise MaskError unless tokens is [B, T, D] and mask a bool [B, T] for this configuration."""
    expected = (config.n_tokens, config.token_dim)
    if tokens.ndim != 3 or tuple(tokens.shape[1:]) != expected:
        raise MaskError(f"tokens must have shape [B, {expected[0]}, {expected[1]}], got {tuple(tokens.shape)}")
    if mask.dtype != torch.bool or tuple(mask.shape) != tuple(tokens.shape[:2]):
        raise MaskError(
            f"mask must be a bool tensor of shape {tuple(tokens.shape[:2])} (True = unknown), "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )


def slt_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """alpha * L1_masked + beta * L1_nonmasked per example (paper Eqs. 1 and 2), batch-averaged; -> (loss, logs).

    pred, target [B, T, D]; mask [B, T] bool (True = masked). With M masked tokens of N per example,
    alpha = M / N and beta = (N - M) / N, so every tile weighs the same whatever the mask; a term whose token set
    is empty (M = 0 or M = N) contributes zero. The L1 terms are means over their tokens and the D numbers.
    """
    n = mask.shape[1]
    per_token = (pred - target).abs().mean(dim=-1)  # [B, T]
    weight = mask.to(per_token.dtype)
    masked_count = weight.sum(dim=1)  # [B], M
    known_count = n - masked_count  # [B], N - M
    l1_masked = (per_token * weight).sum(dim=1) / masked_count.clamp_min(1)  # [B]
    l1_known = (per_token * (1 - weight)).sum(dim=1) / known_count.clamp_min(1)  # [B]
    per_example = (masked_count / n) * l1_masked + (known_count / n) * l1_known  # [B]
    loss = per_example.mean()
    # the logged terms average over the examples that have such tokens at all
    logs = {
        "loss": loss.item(),
        "l1_masked": (l1_masked.sum() / (masked_count > 0).sum().clamp_min(1)).item(),
        "l1_known": (l1_known.sum() / (known_count > 0).sum().clamp_min(1)).item(),
    }
    return loss, logs
