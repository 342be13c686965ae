"""The cell-centred sample grid on the cube [-1, 1]^3 and the normalization of meshes into it.

Conventions (``docs/conventions.md``; the paper does not fix them):
- Samples sit at cell centres of an N^3 partition of [-1, 1]^3: x_i = -1 + (2i + 1) / N, i = 0..N-1, so tile k along
  an axis covers exactly [-1 + k*2p/N, -1 + (k+1)*2p/N] and the tiles partition the cube.
- Arrays are indexed [x, y, z] (numpy 'ij' order). Up is +y; "bottom" means low y.
- x_cube = (x_mesh - center) * scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poclab.errors import MeshError, ResolutionError


def check_resolution(resolution: int, tile_size: int = 1) -> int:
    """Return ``resolution`` as an int, or raise ResolutionError unless it is a positive multiple of ``tile_size``."""
    try:
        n = int(resolution)
    except (TypeError, ValueError):
        raise ResolutionError(f"resolution must be an integer, got {resolution!r}") from None
    if n != resolution or n <= 0 or n % tile_size != 0:
        hint = f"a positive multiple of the tile size {tile_size}" if tile_size > 1 else "a positive integer"
        raise ResolutionError(f"resolution {resolution!r} is not {hint}; use e.g. {max(tile_size, 1) * 4}")
    return n


def cell_centers(resolution: int) -> np.ndarray:
    """(N,) float64 coordinates of the cell centres along one axis: -1 + (2i + 1) / N."""
    n = check_resolution(resolution)
    return -1.0 + (2.0 * np.arange(n) + 1.0) / n


def grid_points(resolution: int) -> np.ndarray:
    """(N^3, 3) float64 sample positions in [x, y, z] 'ij' order: row r is index (r // N^2, (r // N) % N, r % N)."""
    c = cell_centers(resolution)
    xs, ys, zs = np.meshgrid(c, c, c, indexing="ij")
    return np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1)


def voxel_size(resolution: int) -> float:
    """Edge length of one grid cell in cube units (2 / N)."""
    return 2.0 / check_resolution(resolution)


@dataclass(frozen=True)
class Normalization:
    """A uniform scale and translation into the cube: ``x_cube = (x_mesh - center) * scale``."""

    center: tuple[float, float, float]
    scale: float

    @classmethod
    def fit(cls, vertices: np.ndarray, pad: float = 0.05) -> "Normalization":
        """Centre the bounding box at the origin and scale its longest side to span [-1 + pad, 1 - pad]."""
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        extent = float((hi - lo).max())
        if not np.isfinite(extent) or extent <= 0:
            raise MeshError("mesh has zero extent (all vertices coincide); give a mesh with a non-degenerate bounding box")
        center = (lo + hi) / 2.0
        return cls(center=tuple(float(c) for c in center), scale=(2.0 - 2.0 * pad) / extent)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Mesh coordinates -> cube coordinates."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.center)) * self.scale

    def invert(self, points: np.ndarray) -> np.ndarray:
        """Cube coordinates -> mesh coordinates."""
        return np.asarray(points, dtype=np.float64) / self.scale + np.asarray(self.center)
