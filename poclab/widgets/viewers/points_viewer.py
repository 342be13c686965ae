"""A 3D point cloud coloured by value (pythreejs Points), e.g. the p^3 SDF samples of one tile.

Colours come from the same diverging map as the slices (red inside, blue outside, white at the surface), centred
on 0 and scaled by the largest |value|. Like the mesh buffers, the arrays keep a fixed capacity so that showing
another tile of the same size only rewrites their contents; unused rows repeat the first point and draw nothing new.
"""

from __future__ import annotations

import numpy as np
import pythreejs as three

from poclab.errors import SDFError
from poclab.widgets.viewers.base import Viewer
from poclab.widgets.viewers.buffers import capacity_for
from poclab.widgets.viewers.mesh_viewer import DEFAULT_CAMERA_POSITION, make_camera
from poclab.widgets.plots.static import SDF_COLORMAP


def diverging_colors(values: np.ndarray) -> np.ndarray:
    """(M, 3) float32 RGB in [0, 1] for (M,) signed values, white at 0, symmetric about 0."""
    from matplotlib import colormaps

    limit = max(float(np.abs(values).max(initial=0.0)), 1e-12)
    return colormaps[SDF_COLORMAP](0.5 + 0.5 * np.asarray(values) / limit)[:, :3].astype(np.float32)


class PointsViewer(Viewer):
    """Points (M, 3) in cube units coloured by values (M,); :meth:`set_points` swaps them in place.

    Each point set is drawn around the centre of its bounding box, so that it fills the view wherever it lies in
    the cube (one tile's samples, say); the camera frames the size of the first set given.
    """

    def __init__(self, points: np.ndarray, values: np.ndarray, *, width: int = 320, height: int = 320,
                 point_size: float = 0.03):
        points = np.asarray(points, dtype=np.float32)
        capacity = capacity_for(len(points))
        zeros = np.zeros((capacity, 3), dtype=np.float32)
        self.geometry = three.BufferGeometry(
            attributes={"position": three.BufferAttribute(zeros), "color": three.BufferAttribute(zeros.copy())}
        )
        self.material = three.PointsMaterial(vertexColors="VertexColors", size=point_size, sizeAttenuation=True)
        self.points = three.Points(self.geometry, self.material)
        extent = float(np.ptp(points, axis=0).max()) if len(points) else 2.0
        # The camera orbits the origin, where set_points puts the centre of each point set. An orbit target
        # elsewhere is not reliable: until the first drag, the browser may turn the camera towards the origin
        # whatever target the controls were given, and a tile away from the centre of the cube was then not in view.
        eye = np.asarray(DEFAULT_CAMERA_POSITION) * max(extent, 1e-3) / 2.0  # MeshViewer's direction, scaled
        self.camera = make_camera(width / height, position=tuple(eye.tolist()), target=(0.0, 0.0, 0.0))
        # The camera stays out of the scene, as in MeshViewer.
        scene = three.Scene(children=[self.points], background="#f4f4f4")
        self.controls = three.OrbitControls(controlling=self.camera, target=(0.0, 0.0, 0.0))
        self.widget = three.Renderer(camera=self.camera, scene=scene, controls=[self.controls],
                                     width=width, height=height)
        self.count = 0
        self.set_points(points, values)

    def set_points(self, points: np.ndarray, values: np.ndarray) -> None:
        """Show new points (M, 3) with values (M,)."""
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if len(values) != len(points):
            raise SDFError(f"{len(points)} points but {len(values)} values; give one value per point")
        attributes = self.geometry.attributes
        capacity = len(attributes["position"].array)
        if len(points) > capacity:  # outgrown: swap in larger attributes (a resize in place would not redraw)
            capacity = capacity_for(len(points))
            zeros = np.zeros((capacity, 3), dtype=np.float32)
            # A new geometry: pythreejs cannot swap the attributes of one the browser has (see buffers.py).
            attributes = {"position": three.BufferAttribute(zeros), "color": three.BufferAttribute(zeros.copy())}
            self.geometry = self.points.geometry = three.BufferGeometry(attributes=attributes)
        colors = diverging_colors(values)
        if len(points):
            points = points - (points.min(axis=0) + points.max(axis=0)) / 2  # drawn around the origin
        fill = max(capacity - len(points), 0)
        # Padding repeats the first point: it draws over itself, so no stray point appears at the origin.
        attributes["position"].array = np.concatenate([points, np.repeat(points[:1], fill, axis=0)]).astype(np.float32)
        attributes["color"].array = np.concatenate([colors, np.repeat(colors[:1], fill, axis=0)]).astype(np.float32)
        self.count = len(points)

    def __repr__(self) -> str:
        return f"PointsViewer({self.count} points)"
