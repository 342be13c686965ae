"""The tile grid in 3D: a T^3 grid of cubes coloured by a tile mask, and a wireframe overlay for a mesh viewer.

Tiles follow poclab's token order (``docs/conventions.md``): token t has tile coordinates (i, j, k) with
t = (i * T + j) * T + k and covers [-1 + i*s, -1 + (i+1)*s] x ... with side s = 2 / T. A mask has one entry per
token, 1 = masked (unknown), 0 = known, as in MAE (``docs/conventions.md``, "Masks").
"""

from __future__ import annotations

import numpy as np
import pythreejs as three
import trimesh

from poclab.errors import MaskError
from poclab.geometry.tiles import tile_bounds
from poclab.widgets.viewers.base import Viewer
from poclab.widgets.viewers.buffers import IndexedBuffers, mesh_arrays
from poclab.widgets.viewers.mesh_viewer import MeshViewer
from poclab.widgets.plots.static import KNOWN_COLOR, MASKED_COLOR

# Cubes are drawn a little smaller than their tile so neighbouring tiles read as separate blocks.
CUBE_SHRINK = 0.86


def check_tile_mask(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """A (T^3,) bool mask in token order and T, from any array of T^3 zeros and ones; else MaskError."""
    flags = np.asarray(mask).reshape(-1)
    t = round(len(flags) ** (1 / 3))
    if len(flags) == 0 or t**3 != len(flags) or not np.isin(flags, (0, 1)).all():
        raise MaskError(f"expected a 0/1 mask over T^3 tiles in token order, got {len(flags)} values")
    return flags.astype(bool), t


def tile_cubes(tokens: np.ndarray, tiles_per_axis: int, shrink: float = CUBE_SHRINK) -> trimesh.Trimesh:
    """One closed box per token in ``tokens``, shrunk about its tile centre; faces unshared so each is flat-shaded."""
    bounds = tile_bounds(tiles_per_axis)[np.asarray(tokens, dtype=np.int64)]
    side = shrink * 2.0 / tiles_per_axis
    boxes = [
        trimesh.creation.box(extents=(side, side, side), transform=trimesh.transformations.translation_matrix(c))
        for c in bounds.mean(axis=1)
    ]
    if not boxes:
        return trimesh.Trimesh()
    cubes = trimesh.util.concatenate(boxes)
    cubes.unmerge_vertices()
    return cubes


class TileGridViewer(Viewer):
    """A T^3 grid of cubes: known tiles solid blue, masked tiles faint orange; :meth:`set_mask` recolours in place.

    ``known`` and ``masked`` are the :class:`~poclab.widgets.viewers.buffers.IndexedBuffers` of two meshes in one scene
    (``viewer``); every mask rewrites their contents, the pythreejs objects stay the same.
    """

    def __init__(self, mask: np.ndarray, *, width: int = 320, height: int = 320, title: str = ""):
        self.viewer = MeshViewer(width=width, height=height, color=KNOWN_COLOR, title=title)
        self.known = self.viewer.buffers
        self.masked = IndexedBuffers()
        self.masked_mesh = self.masked.make_mesh(
            three.MeshStandardMaterial(color=MASKED_COLOR, transparent=True, opacity=0.18, depthWrite=False)
        )
        self.viewer.add(self.masked_mesh)
        self.widget = self.viewer.widget
        flags, t = check_tile_mask(mask)
        for buffers in (self.known, self.masked):  # room for all tiles: every later mask reuses the same attributes
            buffers.reserve(24 * t**3, 12 * t**3)
        self.set_mask(flags)

    def set_mask(self, mask: np.ndarray) -> None:
        """Show a new (T^3,) mask (1 = masked, 0 = known)."""
        flags, t = check_tile_mask(mask)
        self.mask, self.tiles_per_axis = flags, t
        self.known.update(*mesh_arrays(tile_cubes(np.flatnonzero(~flags), t)))
        self.masked.update(*mesh_arrays(tile_cubes(np.flatnonzero(flags), t)))

    def __repr__(self) -> str:
        return f"TileGridViewer({int((~self.mask).sum())} of {self.mask.size} tiles known)"


def grid_line_segments(tiles_per_axis: int) -> np.ndarray:
    """(L, 2, 3) float32 end points of every tile edge of the T^3 grid over [-1, 1]^3."""
    edges = np.linspace(-1.0, 1.0, tiles_per_axis + 1)
    segments = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for u in edges:
            for v in edges:
                start, end = np.zeros(3), np.zeros(3)
                start[others], end[others] = (u, v), (u, v)
                start[axis], end[axis] = -1.0, 1.0
                segments.append((start, end))
    return np.asarray(segments, dtype=np.float32)


class TileOverlay:
    """Tile borders as thin grey lines plus one highlighted tile as a green box, to add to a :class:`MeshViewer`.

    ``group`` is the pythreejs object to add (``viewer.add(overlay.group)``). :meth:`select` moves the highlight by
    changing the box's ``position``, never its geometry: pythreejs redraws when an object's ``position`` is set from
    Python, but not when its ``rotation`` is.
    """

    def __init__(self, tiles_per_axis: int, tile: tuple[int, int, int] | None = None):
        self.tiles_per_axis = int(tiles_per_axis)
        side = 2.0 / self.tiles_per_axis
        grid = three.LineSegments(
            three.BufferGeometry(attributes={"position": three.BufferAttribute(grid_line_segments(self.tiles_per_axis))}),
            three.LineBasicMaterial(color="#777777", transparent=True, opacity=0.5),
        )
        box_edges = three.EdgesGeometry(three.BoxBufferGeometry(side, side, side))
        self.highlight = three.LineSegments(box_edges, three.LineBasicMaterial(color="#2ca02c", linewidth=2))
        self.group = three.Group(children=[grid, self.highlight])
        self.select(tile)

    def select(self, tile: tuple[int, int, int] | None) -> None:
        """Highlight tile (i, j, k), or hide the highlight with None."""
        if tile is None:
            self.highlight.visible = False
            return
        i, j, k = (int(c) for c in tile)
        t = self.tiles_per_axis
        if not all(0 <= c < t for c in (i, j, k)):
            raise MaskError(f"tile {tuple(tile)} is outside the {t}x{t}x{t} grid; use coordinates 0..{t - 1}")
        side = 2.0 / t
        self.highlight.position = tuple(-1.0 + (c + 0.5) * side for c in (i, j, k))
        self.highlight.visible = True
