"""Random tiles near a surface, for P-VAE training (paper section 3.1; units: ``docs/conventions.md``).

A training tile is a cube of side ``d`` sampled at ``p^3`` cell centres. Its centre is a uniform surface point moved
by an offset ~ N(0, d/3) per axis, and ``d ~ U[d_min, d_max]`` (paper: [0.1, 1] in cube units). Values are divided
by the tile's side length so that they are scale-free: a tile that contains surface then has |values| <= sqrt(3),
and one voxel of any tile is 1/p in these units. The tiles of a shape's own grid (side 2p/N) are normalized by the
same rule at completion time, see :func:`normalize_grid_tiles`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from poclab.errors import ResolutionError
from poclab.geometry.sdf import sdf_at_points
from poclab.geometry.tiles import grid_to_tiles


@dataclass(frozen=True)
class TileBatch:
    """Sampled tiles: ``values`` (K, p, p, p) float32 SDF / side, ``centers`` (K, 3) and ``sides`` (K,) in cube units."""

    values: np.ndarray
    centers: np.ndarray
    sides: np.ndarray


def tile_offsets(tile_size: int) -> np.ndarray:
    """(p^3, 3) cell-centre offsets of a unit tile, in [-1/2, 1/2]^3, 'ij' order (multiply by the side length)."""
    p = int(tile_size)
    c = (np.arange(p) + 0.5) / p - 0.5
    a, b, e = np.meshgrid(c, c, c, indexing="ij")
    return np.stack([a.ravel(), b.ravel(), e.ravel()], axis=1)


def sample_surface_tiles(
    mesh: trimesh.Trimesh,
    count: int,
    tile_size: int,
    seed: int | np.random.Generator = 0,
    side_range: tuple[float, float] = (0.1, 1.0),
) -> TileBatch:
    """Sample ``count`` tiles of ``tile_size``^3 exact SDF values around the surface of ``mesh`` (cube coordinates).

    Deterministic for a given integer ``seed`` (or Generator state).
    """
    if count < 0 or tile_size <= 0:
        raise ResolutionError(f"need count >= 0 and tile_size > 0, got count={count}, tile_size={tile_size}")
    rng = np.random.default_rng(seed)
    lo, hi = side_range
    if not 0 < lo <= hi:
        raise ResolutionError(f"side_range must satisfy 0 < min <= max, got {side_range}")
    # Area-weighted surface points: pick a face by area, then a uniform barycentric point inside it.
    areas = mesh.area_faces
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    tri = mesh.triangles[faces]  # (K, 3, 3)
    points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])

    sides = rng.uniform(lo, hi, size=count)
    centers = points + rng.normal(size=(count, 3)) * (sides / 3.0)[:, None]
    offsets = tile_offsets(tile_size)  # (p^3, 3)
    queries = centers[:, None, :] + offsets[None, :, :] * sides[:, None, None]  # (K, p^3, 3)
    values = sdf_at_points(mesh, queries.reshape(-1, 3)).reshape(count, tile_size, tile_size, tile_size)
    values = values / sides[:, None, None, None].astype(np.float32)
    return TileBatch(values=values.astype(np.float32), centers=centers, sides=sides)


def normalize_grid_tiles(tiles: np.ndarray, resolution: int):
    """Divide the tiles of an N^3 grid, (..., T, p, p, p), by their side length 2p/N (the training-time rule)."""
    p = tiles.shape[-1]
    return tiles / (2.0 * p / resolution)


def normalized_grid_tiles(sdf: np.ndarray, tile_size: int, resolution: int) -> np.ndarray:
    """An (N, N, N) SDF in cube units -> its tiles (T, p, p, p), float32, tile-normalized: the P-VAE's input."""
    tiles = grid_to_tiles(np.asarray(sdf, dtype=np.float32), tile_size)
    return normalize_grid_tiles(tiles, resolution).astype(np.float32, copy=False)


def denormalize_grid_tiles(tiles, resolution: int):
    """Inverse of :func:`normalize_grid_tiles`: back to cube units."""
    p = tiles.shape[-1]
    return tiles * (2.0 * p / resolution)
