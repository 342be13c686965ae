"""The sign of poclab's SDF on the closed real meshes agrees with a reference that shares no code with it.

poclab's ``winding`` sign comes from generalized winding numbers (evaluated sparsely, region by region); the
reference here is trimesh's ray-based containment (``Trimesh.contains``: rays cast through an rtree of the faces,
the crossings counted), a different algorithm in a different library. Away from the surface, beyond two voxels,
both must say the same for every point; a point closer than that may round either way.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from poclab.data.real_meshes import REAL_MESHES, available_real_meshes, load_real_mesh
from poclab.geometry.grid import grid_points, voxel_size
from poclab.geometry.sdf import mesh_to_sdf

RESOLUTION = 64
MARGIN_VOXELS = 2  # |sdf| beyond this many voxels: the point is clearly on one side
POINTS_PER_SIDE = 1000  # inside and outside each: trimesh's ray test costs about 4 ms a point on the 56k-face bunny
RAY_BATCH = 250  # trimesh intersects every ray with every face in its bounding box: batches bound the memory
MIN_AGREEMENT = 0.995
SLOW_MESHES = {"bunny", "cow"}  # the most faces: 10 to 20 s of ray tests

CLOSED = [entry.name for entry in REAL_MESHES if entry.closed]


def _closed_mesh_params():
    installed = set(available_real_meshes())
    for name in CLOSED:
        marks = [pytest.mark.slow] if name in SLOW_MESHES else []
        if name not in installed:
            marks.append(pytest.mark.skip(reason=f"the package that ships {name!r} is not installed"))
        yield pytest.param(name, marks=marks, id=name)


def _sample(sdf: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices of grid points clearly inside or outside: every side gets POINTS_PER_SIDE (or all it has), and half
    of the outside ones lie in the band just beyond the margin, where a wrong sign would first show."""
    margin = MARGIN_VOXELS * voxel_size(RESOLUTION)
    inside = np.flatnonzero(sdf < -margin)
    outside = np.flatnonzero(sdf > margin)
    band = np.flatnonzero((sdf > margin) & (sdf < 2 * margin))

    def pick(candidates: np.ndarray, count: int) -> np.ndarray:
        return rng.choice(candidates, size=min(count, len(candidates)), replace=False)

    return np.unique(np.concatenate([pick(inside, POINTS_PER_SIDE), pick(band, POINTS_PER_SIDE // 2),
                                     pick(outside, POINTS_PER_SIDE // 2)]))


def _ray_inside(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    reference = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    return np.concatenate([reference.contains(points[i:i + RAY_BATCH]) for i in range(0, len(points), RAY_BATCH)])


@pytest.mark.parametrize("name", list(_closed_mesh_params()))
def test_winding_sign_agrees_with_trimesh_ray_containment(name):
    mesh = load_real_mesh(name)
    assert mesh.is_watertight  # ray parity is only defined for a closed surface
    sdf = mesh_to_sdf(mesh, RESOLUTION).ravel()
    chosen = _sample(sdf, np.random.default_rng(0))
    inside = sdf[chosen] < 0
    assert inside.any() and not inside.all()  # both sides are tested
    agree = inside == _ray_inside(mesh, grid_points(RESOLUTION)[chosen])
    assert agree.mean() >= MIN_AGREEMENT, (
        f"{name}: poclab's sign and trimesh's rays agree on {agree.mean():.4f} of {len(agree)} points "
        f"({(~agree[inside]).sum()} of poclab's inside points and {(~agree[~inside]).sum()} outside ones differ)"
    )
