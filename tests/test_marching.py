"""Marching cubes: coordinates, orientation, watertightness, analytic volume and area, border caps, errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import sphere_sdf_grid
from poclab.errors import SDFError
from poclab.geometry.grid import Normalization, grid_points
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.sdf import mesh_to_sdf


def test_vertices_follow_the_cell_centre_convention():
    # On an exact linear field x - c the crossing is exactly at x = c when c lies between two cell centres.
    n = 16
    x = grid_points(n)[:, 0].reshape(n, n, n)
    mesh = sdf_to_mesh(np.abs(x) - 0.3)  # a slab |x| < 0.3
    interior = (np.abs(mesh.vertices[:, 1:]) < 0.999).all(axis=1)  # off the caps on the y and z cube faces
    np.testing.assert_allclose(np.abs(mesh.vertices[interior, 0]), 0.3, atol=1e-6)


def test_sphere_round_trip_is_watertight_outward_and_close_to_analytic(sphere_mesh):
    r = 0.6
    mesh = sdf_to_mesh(mesh_to_sdf(trimesh.creation.icosphere(subdivisions=4, radius=r), 48))
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * r**3, rel=0.02)
    assert mesh.area == pytest.approx(4 * np.pi * r**2, rel=0.02)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), r, atol=0.01)
    # Outward: every face normal points away from the centre.
    assert (np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center) > 0).all()


def test_box_round_trip_volume_and_area(box_mesh):
    mesh = sdf_to_mesh(mesh_to_sdf(box_mesh, 48))
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(1.2 * 0.8 * 1.0, rel=0.02)
    # Marching cubes bevels the sharp edges by about a voxel, which costs a few percent of area at 48^3.
    assert mesh.area == pytest.approx(2 * (1.2 * 0.8 + 1.2 * 1.0 + 0.8 * 1.0), rel=0.05)


def test_torus_round_trip_keeps_its_hole(torus_mesh):
    mesh = sdf_to_mesh(mesh_to_sdf(torus_mesh, 48))
    assert mesh.is_watertight
    assert mesh.euler_number == 0  # genus one
    assert mesh.volume == pytest.approx(torus_mesh.volume, rel=0.03)


def test_level_offsets_the_surface():
    grid = sphere_sdf_grid(32, 0.5)
    mesh = sdf_to_mesh(grid, level=0.1)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), 0.6, atol=0.01)


def test_normalization_maps_back_to_mesh_coordinates():
    grid = sphere_sdf_grid(32, 0.5)
    normalization = Normalization(center=(10.0, 0.0, -5.0), scale=0.25)
    cube = sdf_to_mesh(grid)
    world = sdf_to_mesh(grid, normalization=normalization)
    np.testing.assert_allclose(world.vertices, cube.vertices / 0.25 + [10.0, 0.0, -5.0])
    assert world.volume == pytest.approx(cube.volume * 4**3)


def test_a_shape_cut_by_the_border_is_closed_with_caps_on_the_cube_faces():
    grid = sphere_sdf_grid(32, 0.5)
    grid[:16] = -0.2  # the low-x half is "inside" up to the border
    mesh = sdf_to_mesh(grid)
    assert mesh.is_watertight
    assert mesh.bounds[0, 0] == pytest.approx(-1.0)
    # The cap is the low-x cube face, its edges bevelled by half a voxel where the other caps meet it.
    cap = mesh.triangles_center[:, 0] < -1 + 1e-9
    assert mesh.area_faces[cap].sum() == pytest.approx((2.0 - 2.0 / 32) ** 2, rel=1e-6)


@pytest.mark.parametrize("value", [1.0, -1.0])
def test_no_zero_crossing_is_an_error(value):
    with pytest.raises(SDFError, match="never crosses"):
        sdf_to_mesh(np.full((8, 8, 8), value, dtype=np.float32))


def test_malformed_grids_are_errors():
    with pytest.raises(SDFError, match="cubic"):
        sdf_to_mesh(np.zeros((4, 4)))
    grid = sphere_sdf_grid(8, 0.5)
    grid[0, 0, 0] = np.nan
    with pytest.raises(SDFError, match="NaN"):
        sdf_to_mesh(grid)
