"""Signed distance fields of triangle meshes on the cell-centred grid (SPEC section 3).

PRELIMINARY version (winding sign only); to be completed with the `shell` method, validation and tests.
"""

from __future__ import annotations

import igl
import numpy as np
import trimesh

from poclab.geometry.grid import check_resolution, grid_points

SIGN_METHODS = ("winding", "shell")


def sdf_at_points(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(M,) float32 signed distance at ``points`` (M, 3): exact unsigned distance, sign from the fast winding number."""
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    q = np.ascontiguousarray(points, dtype=np.float64)
    d2, _, _ = igl.point_mesh_squared_distance(q, v, f)
    w = igl.fast_winding_number(v, f, q)
    return (np.sqrt(d2) * np.where(w > 0.5, -1.0, 1.0)).astype(np.float32)


def mesh_to_sdf(mesh: trimesh.Trimesh, resolution: int, sign: str = "winding") -> np.ndarray:
    """(N, N, N) float32 SDF of a mesh already in cube coordinates, sampled at cell centres, negative inside."""
    n = check_resolution(resolution)
    return sdf_at_points(mesh, grid_points(n)).reshape(n, n, n)
