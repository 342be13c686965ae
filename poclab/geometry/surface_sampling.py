"""Uniform (area-weighted) point samples on triangle-mesh surfaces, each with the normal of its face.

The surface metrics of the paper's appendix B (Chamfer, Hausdorff, F-score, normal consistency; ``docs/metrics.md``)
are estimated on such samples. The paper samples 1M points per surface; :data:`DEFAULT_POINTS` (100k) keeps the
evaluation of a whole split affordable on a CPU (nearest-neighbour queries grow costly, superlinearly in the number
of points, when the two surfaces lie far apart; timings in ``docs/performance.md``), while the sample spacing it
leaves, sqrt(area / points), about 0.003 on a unit-area surface, stays well under the F1 threshold of 0.02.
"""

from __future__ import annotations

import numpy as np
import trimesh

from poclab.errors import MeshError

DEFAULT_POINTS = 100_000


def is_empty_surface(mesh: trimesh.Trimesh) -> bool:
    """True when ``mesh`` has no triangle of positive area (no faces, or all faces degenerate)."""
    return len(mesh.faces) == 0 or not float(mesh.area) > 0.0


def sample_surface(
    mesh: trimesh.Trimesh, n: int = DEFAULT_POINTS, seed: int | np.random.Generator = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly by area on the surface of ``mesh``.

    Args:
        mesh: triangle mesh, in any units; the samples are in the same units and frame.
        n: number of points (positive).
        seed: integer seed or numpy Generator; the same seed gives the same points.

    Returns:
        ``(points, normals)``: (n, 3) float64 positions and (n, 3) float64 unit normals of the face each point lies
        on (the face's winding decides the sign; the metrics use ``|n_x . n_y|`` so orientation does not matter).

    Raises:
        MeshError: if ``mesh`` has no surface to sample (see :func:`is_empty_surface`) or ``n`` is not positive.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise MeshError(f"number of surface points must be a positive integer, got {n!r}")
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshError(f"expected a trimesh.Trimesh to sample, got {type(mesh).__name__}")
    if is_empty_surface(mesh):
        raise MeshError(
            "mesh has no surface to sample (no faces of positive area); "
            "check that marching cubes found a zero crossing or that the file holds triangles"
        )
    points, face_index = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face_index]
    return np.asarray(points, dtype=np.float64), normals
