"""Marching cubes: from an SDF grid on the cell-centred cube grid back to a triangle mesh.

Vertex coordinates follow the sample convention of ``docs/conventions.md``: grid index i along an axis sits at
x = -1 + (2i + 1) / N in cube units. Faces are wound counter-clockwise seen from outside (outward normals, positive
volume) for the poclab sign convention, negative inside.

Where the inside reaches the grid border (a cut-open partial shape, a completion that touches the cube), the grid
is padded with one layer that mirrors each border value about the level, so the surface closes with flat caps that
lie exactly on the faces of the cube [-1, 1]^3 (bevelled by half a voxel where two caps meet) and the output is
always watertight.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from poclab.errors import SDFError
from poclab.geometry.grid import Normalization
from poclab.geometry.sdf import check_sdf_grid


def _close_at_border(sdf: np.ndarray, level: float) -> np.ndarray:
    """(N+2)^3 grid: ``sdf`` with a border layer above ``level`` whose crossing sits midway, on the cube's faces."""
    padded = np.pad(sdf.astype(np.float64), 1, mode="edge")
    border = np.ones(padded.shape, dtype=bool)
    border[1:-1, 1:-1, 1:-1] = False
    edge = padded[border]
    # Linear interpolation puts the crossing halfway between v and 2*level - v, i.e. on the cube face; a small
    # positive floor keeps a border value equal to the level from producing a zero-length crossing.
    floor = level + 1e-6 * max(1.0, float(np.abs(sdf).max()))
    padded[border] = np.where(edge <= level, np.maximum(2.0 * level - edge, floor), edge)
    return padded


def sdf_to_mesh(
    sdf: np.ndarray, level: float = 0.0, normalization: Normalization | None = None
) -> trimesh.Trimesh:
    """Triangle mesh of the ``level`` set of an (N, N, N) SDF grid (negative inside).

    Returns vertices in cube coordinates, or in mesh coordinates (``normalization.invert``) when a Normalization is
    given. Raises SDFError for a malformed grid or one that never crosses ``level`` (all inside or all outside).
    """
    grid = check_sdf_grid(np.asarray(sdf), "sdf")
    n = grid.shape[0]
    level = float(level)
    if not np.isfinite(level):
        raise SDFError(f"level {level!r} must be a finite number; use 0 for the surface")
    if not (grid.min() < level < grid.max()):
        where = "inside" if grid.max() <= level else "outside"
        raise SDFError(
            f"the SDF never crosses level {level:g} (values {grid.min():.4g}..{grid.max():.4g}, every sample is "
            f"{where}); there is no surface to extract: check the grid or pick a level inside that range"
        )
    vertices, faces, _, _ = marching_cubes(_close_at_border(grid, level), level=level, allow_degenerate=False)
    # Index (i + 1) in the padded grid is sample i of the original grid, at -1 + (2i + 1) / N.
    vertices = -1.0 + (2.0 * (vertices - 1.0) + 1.0) / n
    if normalization is not None:
        vertices = normalization.invert(vertices)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
