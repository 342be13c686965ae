"""An interactive 3D mesh viewer (pythreejs) with orbit controls, in-place updates and optional linked cameras.

The scene is set up for poclab's cube [-1, 1]^3 with +y up (``docs/conventions.md``): the camera looks at the origin
from the front-right-above, so "bottom" (low y) is at the bottom of the picture. A key light from the default
viewpoint's side and a weaker fill light from the opposite side keep every side of a shape readable.

Facts about the widget stack (pythreejs in JupyterLab) that shape this module: vertex normals are computed here and
passed in (no ``computeVertexNormals`` round trip). Linked viewers look through one shared camera rather than linking
the cameras' ``position`` and ``quaternion`` with ``jslink``: a linked camera that receives its new position pushes
its old quaternion back through the other link, so three or more linked views drift apart. With one camera every
renderer redraws from the same object whenever a drag ends.
"""

from __future__ import annotations

import ipywidgets
import numpy as np
import pythreejs as three
from scipy.spatial.transform import Rotation

from poclab.widgets.viewers.base import Row, Viewer
from poclab.widgets.viewers.buffers import IndexedBuffers, mesh_arrays

# A viewpoint that frames the whole cube [-1, 1]^3 with a 40 degree field of view.
DEFAULT_CAMERA_POSITION = (2.6, 1.9, 3.2)


def _directional_light(position: tuple[float, float, float], intensity: float) -> three.DirectionalLight:
    """A white light shining from ``position`` towards the origin.

    ``target`` and ``shadow`` are given explicitly: left unset, pythreejs sends them as "uninitialized" and the
    browser logs "Error setting state: t.on is not a function" once per light (pythreejs issue #388). No shadows
    are cast; the shadow camera only has to exist.
    """
    return three.DirectionalLight(
        color="white",
        intensity=intensity,
        position=position,
        target=three.Object3D(),
        shadow=three.DirectionalLightShadow(camera=three.OrthographicCamera(-5, 5, 5, -5, 0.5, 500)),
    )


def scene_lights() -> list[three.Light]:
    """Ambient light, a key light from above the default viewpoint and a fill light from behind and below."""
    return [
        three.AmbientLight(color="white", intensity=0.4),
        _directional_light((4.0, 6.0, 5.0), 0.6),
        _directional_light((-4.0, -2.0, -5.0), 0.3),
    ]


def make_camera(
    aspect: float,
    position: tuple[float, float, float] = DEFAULT_CAMERA_POSITION,
    target: tuple[float, float, float] | None = None,
) -> three.PerspectiveCamera:
    """A camera with +y up and a 40-degree field of view; at the default ``position`` it frames the cube [-1, 1]^3.

    With ``target`` the camera starts turned towards that point: three.js only turns a camera to its orbit target
    on the first interaction, and until then it looks down -z, past anything that is not in front of it.
    """
    camera = three.PerspectiveCamera(position=tuple(position), up=(0.0, 1.0, 0.0), fov=40.0, aspect=aspect)
    if target is not None:  # both forms of the orientation, so that whichever the browser applies last agrees
        quaternion = look_at_quaternion(position, target)
        camera.quaternion = quaternion
        camera.rotation = (*Rotation.from_quat(quaternion).as_euler("XYZ"), "XYZ")  # three.js's intrinsic XYZ
    return camera


def look_at_quaternion(eye, target, up=(0.0, 1.0, 0.0)) -> tuple[float, float, float, float]:
    """The (x, y, z, w) rotation that turns a camera at ``eye`` (whose local -z is its view) towards ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = (eye - target) / np.linalg.norm(eye - target)
    x = np.cross(up, z) / np.linalg.norm(np.cross(up, z))
    axes = np.stack([x, np.cross(z, x), z], axis=1)  # columns: the camera's axes in world coordinates
    return tuple(float(v) for v in Rotation.from_matrix(axes).as_quat())


class MeshViewer(Viewer):
    """A triangle mesh in a pythreejs scene; :meth:`set_mesh` swaps the surface without making a new widget.

    Args:
        mesh: a :class:`trimesh.Trimesh` or a ``(vertices (V, 3), faces (F, 3))`` pair in cube units, or None
            for an empty scene.
        width, height: size of the canvas in pixels.
        color: CSS colour of the surface.
        title: optional caption shown above the canvas.

    Attributes ``mesh`` (the pythreejs Mesh) and ``scene`` stay the same objects for the viewer's life; so do
    ``camera``, ``controls``, ``renderer`` and ``widget``, except that :meth:`link_camera` (called before display)
    gives the linked viewer the shared camera and a renderer for it.
    """

    def __init__(self, mesh=None, *, width: int = 360, height: int = 360, color: str = "#8fa8c8", title: str = ""):
        self.buffers = IndexedBuffers()
        self.material = three.MeshStandardMaterial(color=color, side="DoubleSide", roughness=0.7, metalness=0.05)
        self.mesh = self.buffers.make_mesh(self.material)
        self.size = (width, height)
        self.scene = three.Scene(children=[self.mesh, *scene_lights()], background="white")
        self.camera_links: list[ipywidgets.Link] = []  # browser-side links of the orbit centre made by link_camera
        self._linked = False  # True once this viewer looks through another's camera
        self.title = ipywidgets.HTML(f"<b>{title}</b>") if title else None
        # The camera stays out of the scene so that linked viewers can share it (an object has one parent).
        self._look_through(make_camera(width / height), target=(0.0, 0.0, 0.0))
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
        """Add pythreejs objects (e.g. a :class:`~poclab.widgets.viewers.tile_grid.TileOverlay` ``group``) to the scene."""
        self.scene.children = (*self.scene.children, *objects)

    def _look_through(self, camera: three.PerspectiveCamera, target) -> None:
        """(Re)build ``controls``, ``renderer`` and ``widget`` around ``camera``.

        A pythreejs Renderer binds its redraw listener to the camera it was created with; assigning
        ``renderer.camera`` later draws through the new camera but never redraws when that camera moves. So a
        viewer that joins a shared camera gets a new renderer.
        """
        self.camera = camera
        self.controls = three.OrbitControls(controlling=camera, target=target)
        width, height = self.size
        self.renderer = three.Renderer(
            camera=camera, scene=self.scene, controls=[self.controls], width=width, height=height, antialias=True
        )
        self.widget = ipywidgets.VBox([self.title, self.renderer]) if self.title else self.renderer

    def link_camera(self, other: "MeshViewer") -> None:
        """Make ``other`` look through this viewer's camera: orbiting either moves both.

        Call it before ``other`` is displayed: ``other`` gets a new renderer and ``widget`` on the shared camera.
        The orbit centres are linked in the browser, so panning one view moves the point the others orbit around.
        """
        if other.size != self.size:
            raise ValueError(f"linked viewers share one camera and so need one size; got {self.size} and {other.size}")
        if other is self or self._linked or other._linked or other.camera_links:
            raise ValueError("one of these viewers is already linked (or they are one viewer); link each viewer "
                             "once, from the viewer whose camera is shared, e.g. with linked_viewers(a, b, c)")
        replaced = (other.renderer, other.controls, other.camera)  # other's own, used by nothing else
        other._look_through(self.camera, target=self.controls.target)
        other._linked = True
        for widget in replaced:
            widget.close()  # free their browser-side models now, not when the kernel stops
        self.camera_links.append(ipywidgets.jslink((self.controls, "target"), (other.controls, "target")))

    def __repr__(self) -> str:
        return f"MeshViewer({self.buffers.vertex_count} vertices, {self.buffers.face_count} faces)"


def linked_viewers(*viewers: MeshViewer) -> Row:
    """Lay ``viewers`` side by side with one shared camera: orbiting any of them moves all."""
    for other in viewers[1:]:
        viewers[0].link_camera(other)
    return Row(*viewers)
