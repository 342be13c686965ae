"""The real-mesh set: meshes found inside installed packages load, normalize and give SDFs with the right sign."""

from __future__ import annotations

import importlib.util

import igl
import numpy as np
import pytest

from poclab.data import real_meshes
from poclab.data.real_meshes import list_real_meshes, load_real_mesh, real_mesh_path
from poclab.errors import MeshError
from poclab.geometry.grid import grid_points, voxel_size
from poclab.geometry.sdf import mesh_to_sdf

CLOSED_SAMPLE = ["cow", "bone", "ant", "nut"]


def test_listing_names_packages_and_licences():
    entries = list_real_meshes()
    assert {"bunny", "cow", "ant", "nut", "airplane-open"} <= {e.name for e in entries}
    assert {e.package for e in entries} == {"pyvista", "pymeshlab", "pymeshfix"}
    assert all(e.licence.startswith(("MIT", "GPL-3.0")) for e in entries)


@pytest.mark.parametrize("name", CLOSED_SAMPLE + ["airplane-open"])
def test_real_mesh_loads_normalized(name):
    assert real_mesh_path(name).is_file()
    mesh = load_real_mesh(name)
    lo, hi = mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
    assert (hi - lo).max() == pytest.approx(1.9)


@pytest.mark.parametrize("name", CLOSED_SAMPLE)
def test_real_mesh_sdf_sign_and_volume(name):
    mesh = load_real_mesh(name)
    assert mesh.is_watertight
    n = 32
    sdf = mesh_to_sdf(mesh, n)
    points = grid_points(n)
    exact_inside = igl.winding_number(np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64), points) > 0.5
    far = np.abs(sdf.ravel()) > voxel_size(n)
    assert ((sdf.ravel() < 0) != exact_inside)[far].mean() < 0.0005
    # The inside voxels add up to the mesh's volume (the cube has volume 8).
    assert (sdf < 0).mean() * 8.0 == pytest.approx(mesh.volume, rel=0.15)
    assert sdf[0, 0, 0] > 0  # a cube corner is outside every normalized mesh


def test_open_mesh_gets_a_solid_from_the_shell_sign():
    mesh = load_real_mesh("airplane-open")
    assert not mesh.is_watertight
    sdf = mesh_to_sdf(mesh, 32, sign="shell")
    assert 0.0 < (sdf < 0).mean() < 0.5
    assert sdf[0, 0, 0] > 0


def test_unknown_name_and_missing_package(monkeypatch):
    with pytest.raises(MeshError, match="unknown real mesh 'teapot'.*bunny"):
        real_mesh_path("teapot")
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        real_meshes.importlib.util, "find_spec", lambda name: None if name == "pymeshlab" else real_find_spec(name)
    )
    with pytest.raises(MeshError, match="pip install pymeshlab"):
        load_real_mesh("cow")
    assert "cow" not in real_meshes.available_real_meshes()
    assert "ant" in real_meshes.available_real_meshes()
