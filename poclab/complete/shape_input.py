"""Shapes as the models see them: a mesh or SDF file turned into an N^3 grid, and the partial input of a tile mask.

Grids are (N, N, N) float32 SDFs sampled at cell centres of [-1, 1]^3, indexed [x, y, z], negative inside, in cube
units (``docs/conventions.md``). Masks are (T^3,) bool in token order, True = unknown.

The *partial input* of a mask is what a user would observe:

- as an SDF (:func:`partial_sdf`): the given tiles keep their values and every unknown tile is set to
  :data:`FAR_OUTSIDE`, a distance larger than any in the cube, so the unknown region reads as empty space. It is
  the "input only" baseline's grid (nothing completed), whose marching cubes closes the shape with caps where the
  given region ends.
- as a mesh (:func:`partial_mesh`): the faces of the full shape's surface that lie in given tiles (by face centroid),
  an open surface without those caps. The fidelity metric UHD is measured from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from poclab.errors import MaskError, ResolutionError
from poclab.geometry.grid import Normalization
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.mesh_io import load_mesh, normalize_mesh
from poclab.geometry.sdf import check_sdf_grid, load_sdf_npz, mesh_to_sdf
from poclab.geometry.tiles import point_tiles, replace_tiles

FAR_OUTSIDE = 2.0 * math.sqrt(3.0)  # the cube's diagonal: farther than any surface inside [-1, 1]^3


@dataclass(frozen=True)
class ShapeGrid:
    """A shape on the model's grid: ``sdf`` (N, N, N) float32 in cube units, and how it was fitted into the cube
    (``normalization`` maps mesh coordinates to cube coordinates; None for an SDF file without one)."""

    sdf: np.ndarray
    normalization: Normalization | None
    source: Path


def load_shape_grid(path: str | Path, resolution: int, sign: str = "winding", pad: float = 0.05) -> ShapeGrid:
    """Read a mesh (OBJ, PLY, STL, OFF, GLB) or an SDF ``.npz`` file into an N^3 grid for a model of ``resolution``.

    A mesh is normalized into the cube (``pad`` as in :func:`poclab.geometry.mesh_io.normalize_mesh`) and its SDF is
    sampled with the ``sign`` method. An SDF file must already hold an N^3 grid.

    Raises:
        MeshError / SDFError: the file is missing or unreadable.
        ResolutionError: an SDF file's grid is not N^3.
    """
    path = Path(path)
    if path.suffix.lower() == ".npz":
        sdf, normalization = load_sdf_npz(path)
        grid = check_grid(sdf, resolution, f"the SDF in {path}")
        return ShapeGrid(grid, normalization, path)
    mesh, normalization = normalize_mesh(load_mesh(path), pad=pad)
    return ShapeGrid(mesh_to_sdf(mesh, resolution, sign=sign).astype(np.float32), normalization, path)


def check_grid(sdf: np.ndarray, resolution: int, what: str = "the SDF grid") -> np.ndarray:
    """``sdf`` as float32 if it is an (N, N, N) grid for ``N = resolution`` (else ResolutionError) that
    :func:`~poclab.geometry.sdf.check_sdf_grid` accepts: finite floating-point signed distances (else SDFError)."""
    grid = np.asarray(sdf)
    n = int(resolution)
    if grid.shape != (n, n, n):
        raise ResolutionError(
            f"{what} has shape {grid.shape} but the model works on {n}^3 grids; "
            f"resample it at that resolution (e.g. `poclab sdf MESH -r {n}`)"
        )
    return check_sdf_grid(grid, what)


def surface_mesh(sdf: np.ndarray, normalization: Normalization | None = None) -> trimesh.Trimesh:
    """Marching cubes of the zero level; an empty mesh (no faces) when the grid has no zero crossing."""
    if not (sdf.min() < 0.0 < sdf.max()):
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64), process=False)
    return sdf_to_mesh(sdf, level=0.0, normalization=normalization)


def partial_sdf(sdf: np.ndarray, mask: np.ndarray, tile_size: int) -> np.ndarray:
    """(N, N, N) copy of ``sdf`` with every unknown tile (``mask`` True) set to :data:`FAR_OUTSIDE`."""
    return replace_tiles(sdf, mask, FAR_OUTSIDE, tile_size)


def partial_mesh(mesh: trimesh.Trimesh, mask: np.ndarray, tiles_per_axis: int) -> trimesh.Trimesh:
    """The faces of ``mesh`` (cube coordinates) whose centroid lies in a given tile (``mask`` False)."""
    t = int(tiles_per_axis)
    mask = _flat_mask(mask, t**3)
    if len(mesh.faces) == 0:
        return mesh.copy()
    token = point_tiles(mesh.triangles_center, t)
    kept = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces[~mask[token]], process=False)
    kept.remove_unreferenced_vertices()
    return kept


def _flat_mask(mask: np.ndarray, n_tiles: int) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.size != n_tiles:
        raise MaskError(f"the tile mask has {mask.size} entries but the grid has {n_tiles} tiles; pass one per tile")
    return mask.reshape(-1).astype(bool)
