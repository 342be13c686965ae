"""Mesh reading, validation, normalization and writing."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh

from poclab.errors import MeshError
from poclab.geometry.mesh_io import MESH_FORMATS, check_mesh_path, load_mesh, normalize_mesh, save_mesh


@pytest.mark.parametrize("suffix", MESH_FORMATS)
def test_save_then_load_keeps_the_shape(box_mesh, tmp_path, suffix):
    path = save_mesh(box_mesh, tmp_path / f"box{suffix}")
    loaded = load_mesh(path)
    assert len(loaded.faces) == 12
    assert loaded.is_watertight  # STL stores loose triangles: vertices must have been merged
    assert loaded.volume == pytest.approx(box_mesh.volume, rel=1e-5)
    np.testing.assert_allclose(loaded.bounds, box_mesh.bounds, atol=1e-5)


@pytest.mark.parametrize("suffix", [".obj", ".off"])
@pytest.mark.parametrize("size", [1e-6, 1.0, 1e6])
def test_text_formats_keep_small_meshes_to_their_own_precision(tmp_path, suffix, size):
    """A mesh in its own units (a part 1e-6 across, away from the origin) comes back to 1e-6 of its size, with no
    vertices merged by rounding: OBJ's fixed 8 decimals alone would keep only 1e-2 of it."""
    mesh = trimesh.creation.icosphere(3, radius=0.5 * size)
    mesh.apply_translation([5 * size, -3 * size, 2 * size])
    loaded = load_mesh(save_mesh(mesh, tmp_path / f"part{suffix}"))
    assert len(loaded.vertices) == len(mesh.vertices)
    assert np.abs(np.sort(loaded.vertices, axis=0) - np.sort(mesh.vertices, axis=0)).max() <= 1e-6 * size
    text = (tmp_path / f"part{suffix}").read_text().splitlines()
    vertex = next(line for line in text if line.startswith("v ")) if suffix == ".obj" else text[2]
    decimals = len(vertex.split()[-1].split(".")[1])
    assert decimals == ({".obj": 8, ".off": 10}[suffix] if size >= 1 else 14)  # never fewer than trimesh writes


def test_save_is_atomic_and_replaces(box_mesh, sphere_mesh, tmp_path):
    path = tmp_path / "shape.ply"
    save_mesh(box_mesh, path)
    save_mesh(sphere_mesh, path)
    assert len(load_mesh(path).faces) == len(sphere_mesh.faces)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shape.ply"]  # no temporary file left behind


def test_glb_scene_is_merged_with_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(extents=(1, 1, 1)), transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    scene.add_geometry(trimesh.creation.box(extents=(1, 1, 1)), transform=trimesh.transformations.translation_matrix([-3, 0, 0]))
    path = tmp_path / "scene.glb"
    scene.export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 24
    np.testing.assert_allclose(mesh.bounds, [[-3.5, -0.5, -0.5], [3.5, 0.5, 0.5]], atol=1e-6)


def test_normalize_mesh_fills_the_padded_cube(box_mesh):
    shifted = box_mesh.copy()
    shifted.apply_scale(7.0)
    shifted.apply_translation([10.0, -4.0, 2.0])
    cube, normalization = normalize_mesh(shifted, pad=0.05)
    lo, hi = cube.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    assert (hi - lo).max() == pytest.approx(1.9)
    # The box's proportions survive (uniform scale) and the normalization maps back exactly.
    np.testing.assert_allclose((hi - lo) / (hi - lo).max(), np.array([1.2, 0.8, 1.0]) / 1.2)
    np.testing.assert_allclose(normalization.invert(cube.vertices), shifted.vertices, atol=1e-9)


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "name, text, expected",
    [
        ("empty.obj", "", "empty"),
        ("garbage.ply", "this is not a ply file\n\x00\x01", "not a readable"),
        ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
        ("inf.off", "OFF\n3 1 0\n0 0 0\n1 0 0\ninf 1 0\n3 0 1 2\n", "NaN or infinite"),
        ("cloud.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", "point cloud"),
        ("point.obj", "v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "zero extent"),
        ("huge.obj", "v 0 0 0\nv 1e308 0 0\nv 0 -1e308 0\nf 1 2 3\n", "coordinates reach 1e\\+308.*rescale"),
    ],
)
def test_bad_files_raise_one_line_mesh_errors(tmp_path, name, text, expected):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no library warning on the way (numpy overflow, trimesh casts)
        with pytest.raises(MeshError, match=expected) as info:
            load_mesh(_write(tmp_path, name, text))
    assert "\n" not in str(info.value)
    assert name in str(info.value)


def test_missing_path_and_unknown_extension(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "absent.obj")
    with pytest.raises(MeshError, match="unknown mesh extension '.xyz'.*use one of"):
        load_mesh(_write(tmp_path, "points.xyz", "0 0 0\n"))
    with pytest.raises(MeshError, match="unknown mesh extension"):
        save_mesh(trimesh.creation.box(), tmp_path / "box.dae")
    (tmp_path / "out.obj").mkdir()
    (tmp_path / "results").mkdir()
    for folder in ("out.obj", "results"):  # a folder without an extension is still named as a folder
        with pytest.raises(MeshError, match="is a directory; give a file name"):
            check_mesh_path(tmp_path / folder)
    with pytest.raises(MeshError, match="does not exist; create it first"):
        check_mesh_path(tmp_path / "absent" / "box.obj")
    assert check_mesh_path(tmp_path / "Box.PLY") == ".ply" and not list(tmp_path.glob("Box*"))


def test_normalize_rejects_bad_pad(box_mesh):
    with pytest.raises(MeshError, match="pad"):
        normalize_mesh(box_mesh, pad=1.5)
