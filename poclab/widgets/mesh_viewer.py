"""An interactive 3D mesh viewer (pythreejs) with orbit controls, in-place updates and optional linked cameras.

The scene is set up for poclab's cube [-1, 1]^3 with +y up (SPEC section 2): the camera looks at the origin from
the front-right-above, so "bottom" (low y) is at the bottom of the picture. A directional light rides on the camera,
so the side you look at is always lit.

Facts about the widget stack that shape this module (SPEC section 10): vertex normals are computed here and passed
in (no ``computeVertexNormals`` round trip), and ``quaternion``/``position`` are what redraw a moved object, so
cameras are linked through those two traits.
"""

from __future__ import annotations

import ipywidgets
import pythreejs as three

from poclab.widgets.base import Row, Viewer
from poclab.widgets.buffers import IndexedBuffers, mesh_arrays

# A viewpoint that frames the whole cube [-1, 1]^3 with a 40 degree field of view.
DEFAULT_CAMERA_POSITION = (2.6, 1.9, 3.2)


class MeshViewer(Viewer):
    """A triangle mesh in a pythreejs scene; :meth:`set_mesh` swaps the surface without making a new widget.

    Args:
        mesh: a :class:`trimesh.Trimesh` or a ``(vertices (V, 3), faces (F, 3))`` pair in cube units, or None
            for an empty scene.
        width, height: size of the canvas in pixels.
        color: CSS colour of the surface.
        title: optional caption shown above the canvas.

    Attributes ``mesh`` (the pythreejs Mesh), ``camera``, ``scene`` and ``renderer`` stay the
    same objects for the viewer's life.
    """

    def __init__(self, mesh=None, *, width: int = 360, height: int = 360, color: str = "#8fa8c8", title: str = ""):
        self.buffers = IndexedBuffers()
        self.material = three.MeshStandardMaterial(color=color, side="DoubleSide", roughness=0.7, metalness=0.05)
        self.mesh = self.buffers.make_mesh(self.material)
        self.camera = three.PerspectiveCamera(
            position=DEFAULT_CAMERA_POSITION,
            up=(0.0, 1.0, 0.0),
            fov=40.0,
            aspect=width / height,
            children=[three.DirectionalLight(color="white", intensity=0.7, position=(3.0, 5.0, 1.0))],
        )
        self.scene = three.Scene(
            children=[self.mesh, self.camera, three.AmbientLight(color="white", intensity=0.45)], background="white"
        )
        self.controls = three.OrbitControls(controlling=self.camera, target=(0.0, 0.0, 0.0))
        self.renderer = three.Renderer(
            camera=self.camera, scene=self.scene, controls=[self.controls], width=width, height=height, antialias=True
        )
        self.camera_links: list[ipywidgets.Link] = []  # browser-side links made by link_camera
        self.title = ipywidgets.HTML(f"<b>{title}</b>")
        self.widget = ipywidgets.VBox([self.title, self.renderer]) if title else self.renderer
        if mesh is not None:
            self.set_mesh(mesh)

    def set_mesh(self, mesh) -> None:
        """Show ``mesh`` (Trimesh or ``(vertices, faces)``) in place of the current surface."""
        vertices, faces, normals = mesh_arrays(mesh)
        self.buffers.update(vertices, faces, normals)

    def set_color(self, color: str) -> None:
        """Change the surface colour (a CSS colour string)."""
        self.material.color = color

    def add(self, *objects: three.Object3D) -> None:
        """Add pythreejs objects (e.g. a :class:`~poclab.widgets.tile_grid.TileOverlay` ``group``) to the scene."""
        self.scene.children = (*self.scene.children, *objects)

    def link_camera(self, other: "MeshViewer") -> None:
        """Make both viewers share one viewpoint: orbiting either moves the other (linked in the browser)."""
        pairs = [(self.camera, other.camera, trait) for trait in ("position", "quaternion")]
        # Both orbit around the same point, else the linked camera would jump on the next drag.
        pairs.append((self.controls, other.controls, "target"))
        self.camera_links.extend(ipywidgets.jslink((a, trait), (b, trait)) for a, b, trait in pairs)

    def __repr__(self) -> str:
        return f"MeshViewer({self.buffers.vertex_count} vertices, {self.buffers.face_count} faces)"


def linked_viewers(*viewers: MeshViewer) -> Row:
    """Lay ``viewers`` side by side with one shared camera: orbiting any of them moves all."""
    for other in viewers[1:]:
        viewers[0].link_camera(other)
    return Row(*viewers)
