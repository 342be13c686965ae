"""The grid round trip through the P-VAE against the tile-by-tile way of writing it out."""

from __future__ import annotations

import numpy as np
import torch

from poclab.geometry.tile_sampling import denormalize_grid_tiles, normalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles, tiles_to_grid
from poclab.models import PVAE, decode_grid, encode_grid, reconstruct_grid
from conftest import small_config

RESOLUTION = 32


def sphere(resolution: int = RESOLUTION, radius: float = 0.6) -> np.ndarray:
    axis = np.linspace(-1.0, 1.0, resolution, dtype=np.float32)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.sqrt(x * x + y * y + z * z) - radius


def model() -> PVAE:
    torch.manual_seed(0)
    return PVAE(small_config(RESOLUTION).vae).eval()


def test_encode_grid_matches_encoding_each_tile_alone_and_leaves_unpicked_tiles_zero():
    pvae, sdf = model(), sphere()
    p = pvae.config.tile_size
    tiles = normalize_grid_tiles(grid_to_tiles(sdf, p), RESOLUTION)
    tokens = encode_grid(pvae, sdf, RESOLUTION)
    assert tokens.shape == (len(tiles), pvae.config.token_dim)
    for t in (0, len(tiles) // 2, len(tiles) - 1):
        torch.testing.assert_close(tokens[t], pvae.encode_tiles(tiles[t : t + 1])[0], atol=1e-5, rtol=0)
    which = np.arange(len(tiles)) % 3 == 0
    picked = encode_grid(pvae, sdf, RESOLUTION, which)
    torch.testing.assert_close(picked[which], tokens[which], atol=1e-5, rtol=0)
    assert not picked[~which].any()
    assert not encode_grid(pvae, sdf, RESOLUTION, np.zeros(len(tiles), bool)).any()


def test_decode_grid_places_each_tile_and_reconstruct_is_the_round_trip():
    pvae, sdf = model(), sphere()
    tokens = encode_grid(pvae, sdf, RESOLUTION)
    grid = decode_grid(pvae, tokens, RESOLUTION)
    assert grid.shape == sdf.shape and grid.dtype == np.float32
    p, t = pvae.config.tile_size, RESOLUTION // pvae.config.tile_size
    index = (1 * t + 0) * t + 1  # tile (1, 0, 1) in token order
    alone = denormalize_grid_tiles(pvae.decode_tokens(tokens[index : index + 1]).numpy(), RESOLUTION)[0]
    np.testing.assert_allclose(grid[p : 2 * p, 0:p, p : 2 * p], alone, atol=1e-6)
    np.testing.assert_allclose(tiles_to_grid(grid_to_tiles(grid, p)), grid)
    np.testing.assert_array_equal(reconstruct_grid(pvae, sdf, RESOLUTION), grid)
