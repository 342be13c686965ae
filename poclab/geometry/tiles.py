"""Cut an N^3 grid into (N/p)^3 tiles of p^3 samples and put them back, exactly.

Token order (``docs/conventions.md``): tiles in row-major [x, y, z] order, so token t has integer tile coordinates
(i, j, k) with t = (i * T + j) * T + k, T = N / p tiles per axis. Both functions work on numpy arrays and torch
tensors alike and accept any number of leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

from poclab.errors import MaskError, ResolutionError


def _permute(x, axes):
    return x.permute(*axes) if hasattr(x, "permute") else x.transpose(axes)


def grid_to_tiles(grid, tile_size: int):
    """[..., N, N, N] -> [..., T^3, p, p, p] with T = N / p, tokens in row-major (i, j, k) order."""
    *batch, nx, ny, nz = grid.shape
    p = int(tile_size)
    if not (nx == ny == nz) or p <= 0 or nx % p != 0:
        raise ResolutionError(
            f"grid of shape {tuple(grid.shape[-3:])} cannot be cut into tiles of {p}^3; "
            f"it must be cubic with a side that is a multiple of {p}"
        )
    t = nx // p
    b = len(batch)
    x = grid.reshape(*batch, t, p, t, p, t, p)  # [..., i, a, j, b, k, c]
    axes = tuple(range(b)) + tuple(b + a for a in (0, 2, 4, 1, 3, 5))
    x = _permute(x, axes)  # [..., i, j, k, a, b, c]
    return x.reshape(*batch, t * t * t, p, p, p)


def tiles_to_grid(tiles):
    """[..., T^3, p, p, p] -> [..., N, N, N]; the exact inverse of :func:`grid_to_tiles`."""
    *batch, count, p, p2, p3 = tiles.shape
    t = round(count ** (1.0 / 3.0))
    if t**3 != count or not (p == p2 == p3):
        raise ResolutionError(
            f"{count} tiles of shape {tuple(tiles.shape[-3:])} do not form a cubic grid; "
            "expected T^3 tiles of p^3 samples"
        )
    b = len(batch)
    x = tiles.reshape(*batch, t, t, t, p, p, p)  # [..., i, j, k, a, b, c]
    axes = tuple(range(b)) + tuple(b + a for a in (0, 3, 1, 4, 2, 5))
    x = _permute(x, axes)  # [..., i, a, j, b, k, c]
    return x.reshape(*batch, t * p, t * p, t * p)


def replace_tiles(grid: np.ndarray, mask: np.ndarray, values, tile_size: int) -> np.ndarray:
    """(N, N, N) float32 copy of ``grid`` whose tiles with ``mask`` True (flat (T^3,) bool, token order) hold
    ``values``: a scalar, or one [p, p, p] block per selected tile ([M, p, p, p], M = mask.sum(), in token order).
    """
    tiles = grid_to_tiles(np.asarray(grid, dtype=np.float32), tile_size).copy()  # [T^3, p, p, p]
    mask = np.asarray(mask).reshape(-1).astype(bool)
    if mask.size != len(tiles):
        raise MaskError(f"the tile mask has {mask.size} entries but the grid has {len(tiles)} tiles; pass one per tile")
    tiles[mask] = values
    return tiles_to_grid(tiles)


def tile_coords(tiles_per_axis: int) -> np.ndarray:
    """(T^3, 3) int64 tile coordinates (i, j, k) of each token, in token order."""
    t = int(tiles_per_axis)
    ii, jj, kk = np.meshgrid(np.arange(t), np.arange(t), np.arange(t), indexing="ij")
    return np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1).astype(np.int64)


def tile_bounds(tiles_per_axis: int) -> np.ndarray:
    """(T^3, 2, 3) float64 lower and upper corners of each tile in cube coordinates, in token order."""
    t = int(tiles_per_axis)
    side = 2.0 / t
    lo = -1.0 + tile_coords(t) * side
    return np.stack([lo, lo + side], axis=1)


def point_tiles(points: np.ndarray, tiles_per_axis: int) -> np.ndarray:
    """(M,) int64 token of the tile that holds each of the (M, 3) ``points`` (cube coordinates).

    Tile k along an axis covers [-1 + k * 2/T, -1 + (k + 1) * 2/T]; a point on a shared face goes to the upper
    tile, and points outside the cube go to the nearest tile (the cube's own surface included).
    """
    t = int(tiles_per_axis)
    ijk = np.clip(np.floor((np.asarray(points, dtype=np.float64) + 1.0) * (t / 2.0)).astype(np.int64), 0, t - 1)
    return (ijk[:, 0] * t + ijk[:, 1]) * t + ijk[:, 2]
