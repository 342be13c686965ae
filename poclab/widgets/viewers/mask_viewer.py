"""A tile mask next to the partial shape it leaves: what the completion model is given.

The partial shape is the part of the full surface that lies in known tiles (mask 0): each face is kept when its
centroid lies in a known tile, so the cut follows tile borders to within one face, as the model's input does.
"""

from __future__ import annotations

import numpy as np
import trimesh

from poclab.widgets.viewers.base import Viewer, ipywidgets_box
from poclab.widgets.viewers.buffers import mesh_arrays
from poclab.widgets.viewers.mesh_viewer import MeshViewer
from poclab.widgets.viewers.tile_grid import TileGridViewer, check_tile_mask


def known_surface(mesh, mask: np.ndarray) -> trimesh.Trimesh:
    """The faces of ``mesh`` (cube units) whose centroid lies in a known tile (mask 0) of the T^3 ``mask``."""
    flags, t = check_tile_mask(mask)
    vertices, faces, _ = mesh_arrays(mesh)
    centroids = vertices[faces].mean(axis=1)
    # Tile index along each axis; clip so a centroid exactly on the border +1 lands in the last tile.
    ijk = np.clip(np.floor((centroids + 1.0) * t / 2.0).astype(np.int64), 0, t - 1)
    keep = ~flags[(ijk[:, 0] * t + ijk[:, 1]) * t + ijk[:, 2]]
    partial = trimesh.Trimesh(vertices, faces[keep], process=False)
    partial.remove_unreferenced_vertices()
    return partial


class MaskViewer(Viewer):
    """The tile mask as 3D cubes beside the partial surface, with linked cameras; :meth:`set_mask` updates both."""

    def __init__(self, mesh, mask: np.ndarray, *, size: int = 320):
        self.full_mesh = mesh
        self.tiles = TileGridViewer(mask, width=size, height=size, title="tile mask (blue = given)")
        self.partial = MeshViewer(width=size, height=size, title="the partial shape")
        self.tiles.viewer.link_camera(self.partial)
        self.widget = ipywidgets_box([self.tiles.widget, self.partial.widget], vertical=False)
        self.set_mask(mask)

    def set_mask(self, mask: np.ndarray) -> None:
        """Show another (T^3,) mask (1 = masked, 0 = known) and the surface it leaves."""
        self.tiles.set_mask(mask)
        self.partial.set_mesh(known_surface(self.full_mesh, mask))

    def __repr__(self) -> str:
        return f"MaskViewer({self.tiles!r}, {self.partial!r})"
