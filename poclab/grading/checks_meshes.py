"""Checkers of notebook ex04 (part 2): an analytic SDF on the grid, and marching cubes back to a mesh.

The sphere is off-centre so that swapped axes show; the grids are small (8^3 to 24^3). Vertex sets are compared
with :func:`poclab.geometry.marching.sdf_to_mesh` by nearest distances both ways, which does not depend on the
order or the number of the vertices.
"""

from __future__ import annotations

import numpy as np
import trimesh

from poclab.geometry.grid import cell_centers, grid_points
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.metrics import nearest_neighbors
from poclab.grading.result import diagnose, fail, need_callable, need_shape, to_numpy

CENTRE = np.array([0.2, -0.1, 0.05])
CENTRE_RULE = "index i sits at the cell centre -1 + (2i + 1)/N"


def _sphere(n: int, radius: float, centre=CENTRE, axes=(0, 1, 2), xs=None, squared=False) -> np.ndarray:
    """(N, N, N) sphere SDF at the cell centres; the keywords build the typical wrong grids."""
    c = cell_centers(n) if xs is None else xs
    grids = np.meshgrid(c, c, c, indexing="ij")
    x, y, z = (grids[a] for a in axes)
    squared_distance = (x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2
    return squared_distance - radius**2 if squared else np.sqrt(squared_distance) - radius


def check_sphere_sdf(sphere_sdf) -> None:
    """``sphere_sdf(n, radius, centre)`` -> (n, n, n): |x - centre| - radius at the cell centres, indexed [x, y, z]
    (negative inside, cube units)."""
    need_callable(sphere_sdf, "sphere_sdf")
    for n, radius in ((8, 0.5), (12, 0.7)):
        what = f"sphere_sdf({n}, {radius}, {tuple(float(c) for c in CENTRE)})"
        got = to_numpy(sphere_sdf(n, radius, CENTRE.copy()), what)
        need_shape(got, (n, n, n), what, "one value per sample of the N^3 grid")
        expected = (np.linalg.norm(grid_points(n) - CENTRE, axis=1) - radius).reshape(n, n, n)
        i = np.arange(n)
        diagnose(got, expected, [
            (-expected, "your SDF is positive inside; poclab's is negative inside and positive outside"),
            (_sphere(n, radius, axes=(1, 0, 2)), "your grid is indexed [y, x, z] (np.meshgrid's default "
                                                 "indexing='xy'); use indexing='ij' so that sdf[i, j, k] is the "
                                                 "value at (x_i, y_j, z_k)"),
            (_sphere(n, radius, axes=(2, 1, 0)), "your grid is indexed [z, y, x]; index it [x, y, z]"),
            (_sphere(n, radius, xs=np.linspace(-1, 1, n)), "your samples lie on the cube's faces (np.linspace(-1, "
                                                           f"1, N)); poclab samples the cell centres, {CENTRE_RULE}"),
            (_sphere(n, radius, xs=-1.0 + 2.0 * i / n), "your samples are the cells' lower corners, half a voxel "
                                                        f"(1/N) too low: {CENTRE_RULE}"),
            (_sphere(n, radius, squared=True), "|x - c|^2 - r^2 has the right sign but is not a distance; use "
                                               "|x - c| - r"),
        ], what)


def _as_mesh(answer, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float, faces (F, 3) int) from a (vertices, faces) pair or a trimesh-like object."""
    if hasattr(answer, "vertices") and hasattr(answer, "faces"):
        answer = (answer.vertices, answer.faces)
    if not isinstance(answer, (tuple, list)) or len(answer) < 2:
        fail(f"{what} must return (vertices, faces): a (V, 3) float array and an (F, 3) integer array")
    vertices, faces = to_numpy(answer[0], "vertices"), to_numpy(answer[1], "faces")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        fail(f"vertices must have shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        fail(f"faces must be an (F, 3) integer array of vertex indices, got {faces.dtype} {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        fail("faces refer to vertex indices that do not exist; return marching_cubes' faces with its vertices")
    return vertices.astype(np.float64), faces


def _same_points(a: np.ndarray, b: np.ndarray, tolerance: float = 1e-6) -> bool:
    """True when every point of a has one of b within ``tolerance`` and the other way round."""
    return bool(nearest_neighbors(a, b)[0].max() < tolerance and nearest_neighbors(b, a)[0].max() < tolerance)


def check_marching_cubes(marching_cubes) -> None:
    """``marching_cubes(sdf, level)`` -> (vertices, faces): the ``level`` set of an (N, N, N) SDF, vertices in cube
    units at the cell centres' positions, faces wound outwards (positive volume)."""
    need_callable(marching_cubes, "marching_cubes")
    n = 24
    sdf = _sphere(n, 0.5)
    for level in (0.0, 0.08):
        what = f"marching_cubes(sdf, level={level})"
        vertices, faces = _as_mesh(marching_cubes(sdf.copy(), level), what)
        expected = np.asarray(sdf_to_mesh(sdf, level).vertices)
        if _same_points(vertices, expected):
            if trimesh.Trimesh(vertices, faces, process=False).volume <= 0:
                fail("your faces are wound inwards (negative volume): for an SDF that is negative inside, skimage's "
                     "marching_cubes winds them outwards already; don't negate the SDF, or flip with faces[:, ::-1]")
            continue
        if np.abs(vertices).max() > 1.5:
            fail(f"your vertices are in grid-index units (0..N-1); map them to cube units: {CENTRE_RULE}")
        index = (expected + 1.0) * n / 2.0 - 0.5  # back to fractional grid indices
        wrong = [
            (-1.0 + 2.0 * index / n, f"your vertices sit half a voxel (1/N) low: {CENTRE_RULE}, not -1 + 2i/N"),
            (-1.0 + 2.0 * (index + 1) / n, f"your vertices sit half a voxel (1/N) high: {CENTRE_RULE}"),
            (-1.0 + 2.0 * index / (n - 1), "you mapped indices as if the samples lay on the cube's faces "
                                           f"(linspace(-1, 1, N)); poclab samples cell centres: {CENTRE_RULE}"),
            (expected[:, ::-1], "your vertex columns are in (z, y, x) order; marching_cubes returns them in the "
                                "array's index order, which is [x, y, z] here"),
        ]
        if level:
            wrong.append((np.asarray(sdf_to_mesh(sdf, -level).vertices),
                          f"your surface is the level {-level:g} set, inside the zero surface; positive levels lie "
                          "outside it (the SDF is negative inside): extract at level=+level"))
            wrong.append((np.asarray(sdf_to_mesh(sdf, 0.0).vertices), "your surface is the zero level set; pass "
                                                                     "level on to marching_cubes"))
        for points, message in wrong:
            if _same_points(vertices, points):
                fail(message)
        radius = np.linalg.norm(vertices - CENTRE, axis=1).mean()
        diagnose(radius, np.linalg.norm(expected - CENTRE, axis=1).mean(), [],
                 f"the mean distance of your vertices from the sphere's centre (level {level:g})", rtol=1e-3)
        fail(f"your vertices differ from poclab.geometry.marching.sdf_to_mesh by up to "
             f"{nearest_neighbors(vertices, expected)[0].max():.3g} (level {level:g})")
