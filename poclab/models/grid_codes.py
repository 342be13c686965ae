"""A whole SDF grid through the P-VAE: tiles in, tokens out, and back (``docs/conventions.md``).

The P-VAE sees one tile at a time, in tile-normalized units (distances divided by the tile's side 2p/N, so a voxel
is 1/p); a completion, the latent cache, refinement and the reconstruction scores all need the same round trip for a
full N^3 grid in cube units:

    sdf (N, N, N) --grid_to_tiles--> (T, p, p, p) --normalize--> P-VAE encoder means --> tokens [T, D]
    tokens [T, D] --P-VAE decoder--> (T, p, p, p) --denormalize--> tiles_to_grid --> sdf (N, N, N)

Tokens are in token order (tile (i, j, k) at index (i * t + j) * t + k, t = N / p), as everywhere in poclab.
"""

from __future__ import annotations

import numpy as np
import torch

from poclab.geometry.tile_sampling import denormalize_grid_tiles, normalized_grid_tiles
from poclab.geometry.tiles import tiles_to_grid
from poclab.models.pvae import PVAE


def encode_grid(pvae: PVAE, sdf: np.ndarray, resolution: int, which: np.ndarray | None = None) -> torch.Tensor:
    """(N, N, N) SDF in cube units -> tokens [T, D] float32: the P-VAE's posterior means of its tiles.

    ``which`` (T,) bool picks the tiles to encode; the others stay zero tokens (a completion's unknown tiles, which
    the SLT replaces by its mask token). ``resolution`` is N, the grid size the tile normalization assumes.
    """
    tiles = normalized_grid_tiles(sdf, pvae.config.tile_size, resolution)
    if which is None:
        return pvae.encode_tiles(tiles)
    selected = np.asarray(which, bool)
    tokens = torch.zeros(len(tiles), pvae.config.token_dim, dtype=torch.float32)
    if selected.any():
        tokens[torch.from_numpy(selected)] = pvae.encode_tiles(tiles[selected])
    return tokens


@torch.no_grad()
def decode_grid(pvae: PVAE, tokens: torch.Tensor, resolution: int) -> np.ndarray:
    """Tokens [T, D] (token order) -> the (N, N, N) float32 SDF in cube units."""
    return grid_from_tiles(pvae.decode_tokens(tokens).numpy(), resolution)


def grid_from_tiles(tiles: np.ndarray, resolution: int) -> np.ndarray:
    """Decoded tiles [T, p, p, p] (tile-normalized, token order) -> the (N, N, N) float32 SDF in cube units."""
    return tiles_to_grid(denormalize_grid_tiles(tiles, resolution)).astype(np.float32)


def reconstruct_grid(pvae: PVAE, sdf: np.ndarray, resolution: int) -> np.ndarray:
    """Encode every tile of ``sdf`` (N, N, N, cube units) and decode the means: the (N, N, N) reconstruction.

    Outside the clamp band the reconstruction saturates at +-clamp (in tile units); its zero level set is the surface.
    """
    return decode_grid(pvae, encode_grid(pvae, sdf, resolution), resolution)
