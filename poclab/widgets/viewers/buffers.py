"""Geometry buffers for pythreejs that change in place.

Browsers keep a GPU buffer per pythreejs ``BufferAttribute``; overwriting its contents is cheap and always redraws,
but growing it from Python is unreliable (the WebGL sub-buffer update of the bundled three.js does not resize).
So every buffer here has a *capacity*: arrays are zero-padded up to it, padded triangles are degenerate (all three
indices 0) and draw nothing. A new surface that fits reuses the same BufferAttribute objects with new contents;
only when it outgrows the capacity is a new, larger geometry built and set on the meshes that show it (the
attributes of a geometry cannot be swapped once the browser has it).

All arrays handed to pythreejs are plain float32 / uint32 numpy arrays: other dtypes make traittypes print a warning
into the notebook.
"""

from __future__ import annotations

import numpy as np
import pythreejs as three
import trimesh

from poclab.errors import MeshError

MIN_CAPACITY = 64


def capacity_for(count: int) -> int:
    """The buffer length (in rows) that holds ``count`` rows: the next power of two, at least :data:`MIN_CAPACITY`."""
    return max(MIN_CAPACITY, 1 << max(int(count) - 1, 0).bit_length())


def padded(array: np.ndarray, capacity: int, dtype: type) -> np.ndarray:
    """``array`` (rows, ...) as ``dtype``, zero-padded along the first axis to ``capacity`` rows."""
    out = np.zeros((capacity, *array.shape[1:]), dtype=dtype)
    out[: len(array)] = array
    return out


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32, faces (F, 3) uint32 and unit vertex normals (V, 3) float32 of a mesh.

    ``mesh`` is a :class:`trimesh.Trimesh`, anything with ``vertices`` and ``faces`` attributes, or a
    ``(vertices, faces)`` pair of arrays. Coordinates are passed through unchanged (cube units for poclab meshes).
    """
    if isinstance(mesh, tuple) and len(mesh) == 2:
        vertices, faces = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    else:
        raise MeshError(f"cannot show {type(mesh).__name__}; pass a trimesh.Trimesh or a (vertices, faces) pair")
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise MeshError(f"faces index vertices outside 0..{len(vertices) - 1}; check the (vertices, faces) pair")
    if len(faces) == 0:
        normals = np.zeros_like(vertices)
    else:
        # trimesh weights face normals by angle, which shades marching-cubes surfaces smoothly.
        normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    return vertices.astype(np.float32), faces.astype(np.uint32), np.asarray(normals, dtype=np.float32)


class IndexedBuffers:
    """Position, normal (and optional colour) attributes plus a triangle index, all of one shared capacity.

    ``geometry`` is the pythreejs BufferGeometry that holds them. Put it into a scene through :meth:`make_mesh`:
    pythreejs cannot swap the attributes of a geometry the browser already has (it warns "Cannot reassign buffer
    geometry attribute" and keeps drawing the old ones), so outgrowing the capacity builds a new geometry and
    hands it to every mesh made here.
    """

    def __init__(self, with_colors: bool = False):
        self.with_colors = with_colors
        self.meshes: list[three.Mesh] = []
        self.vertex_count = 0
        self.face_count = 0
        self._allocate(MIN_CAPACITY, MIN_CAPACITY)

    def make_mesh(self, material: three.Material) -> three.Mesh:
        """A pythreejs Mesh of this geometry (kept on the current geometry when it is replaced)."""
        mesh = three.Mesh(self.geometry, material)
        self.meshes.append(mesh)
        return mesh

    def _allocate(self, vertex_capacity: int, face_capacity: int) -> None:
        self.vertex_capacity, self.face_capacity = vertex_capacity, face_capacity
        rows = np.zeros((vertex_capacity, 3), dtype=np.float32)
        attributes = {"position": three.BufferAttribute(rows), "normal": three.BufferAttribute(rows.copy())}
        if self.with_colors:
            attributes["color"] = three.BufferAttribute(rows.copy())
        index = three.BufferAttribute(np.zeros(3 * face_capacity, dtype=np.uint32))
        self.geometry = three.BufferGeometry(attributes=attributes, index=index)
        for mesh in self.meshes:
            mesh.geometry = self.geometry

    def reserve(self, vertex_count: int, face_count: int) -> None:
        """Make room for a surface of this size now, so later updates up to it keep the same attributes."""
        if vertex_count > self.vertex_capacity or face_count > self.face_capacity:
            self._allocate(max(self.vertex_capacity, capacity_for(vertex_count)), max(self.face_capacity, capacity_for(face_count)))

    def update(self, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray | None = None):
        """Write a new surface: (V, 3) vertices and normals, (F, 3) faces, optional (V, 3) RGB colours in [0, 1]."""
        self.reserve(len(vertices), len(faces))
        attributes = self.geometry.attributes
        attributes["position"].array = padded(vertices, self.vertex_capacity, np.float32)
        attributes["normal"].array = padded(normals, self.vertex_capacity, np.float32)
        if self.with_colors:
            colors = np.ones_like(vertices) if colors is None else colors
            attributes["color"].array = padded(colors, self.vertex_capacity, np.float32)
        self.geometry.index.array = padded(faces, self.face_capacity, np.uint32).ravel()
        self.vertex_count, self.face_count = len(vertices), len(faces)
