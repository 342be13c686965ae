"""A data set from a folder of the user's meshes and SDF files: contents against direct computation and analytic
shapes, splits, categories, updating and resuming, bad files, and training on it through the CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from poclab.cli import main
from poclab.data.dataset import ShapeDataset, open_split, read_index, shape_split
from poclab.data.mesh_dataset import (FLAT_CATEGORY, build_mesh_dataset, category_name, files_dataset_dir,
                                      find_sources)
from poclab.errors import DatasetError
from poclab.geometry.grid import grid_points, voxel_size
from poclab.geometry.mesh_io import load_mesh, normalize_mesh
from poclab.geometry.sdf import mesh_to_sdf, save_sdf_npz

RES = 16


@pytest.fixture()
def source(tmp_path) -> Path:
    """Two category folders in several formats, a file at the top level, an SDF file and files to be ignored."""
    root = tmp_path / "my meshes"
    (root / "Balls").mkdir(parents=True)
    (root / "boxes").mkdir()
    for i in range(3):
        trimesh.creation.icosphere(subdivisions=3, radius=1.0 + i).export(root / "Balls" / f"s{i}.stl")
        trimesh.creation.box(extents=(1.0, 1.0 + 0.5 * i, 1.0)).apply_translation((10.0, 0, 0)).export(
            root / "boxes" / f"b{i}.{('obj', 'ply', 'off')[i]}")
    trimesh.creation.box().export(root / "boxes" / "b3.glb")
    trimesh.creation.torus(1.0, 0.3).export(root / "torus.obj")
    box, _ = normalize_mesh(trimesh.creation.box(extents=(1.0, 2.0, 1.0)))
    save_sdf_npz(root / "boxes" / "grid.npz", mesh_to_sdf(box, RES))
    (root / "notes.txt").write_text("not a shape")
    (root / ".hidden").mkdir()
    trimesh.creation.box().export(root / ".hidden" / "skipped.obj")
    return root


def test_sources_are_found_recursively_in_sorted_order_with_folder_categories(source):
    found = find_sources(source)
    assert [p.as_posix() for p, _ in found] == [
        "Balls/s0.stl", "Balls/s1.stl", "Balls/s2.stl",
        "boxes/b0.obj", "boxes/b1.ply", "boxes/b2.off", "boxes/b3.glb", "boxes/grid.npz", "torus.obj"]
    assert [c for _, c in found] == ["balls"] * 3 + ["boxes"] * 5 + [FLAT_CATEGORY]
    assert category_name("My Chairs!") == "my_chairs_"


def test_shapes_match_direct_computation_and_the_analytic_sphere(source, tmp_path):
    root = build_mesh_dataset(source, tmp_path / "data", resolution=RES, seed=3, progress=False)
    index = read_index(root)
    assert index["complete"] and index["count"] == 9 and index["source"] == "files"
    assert index["categories"] == ["balls", "boxes", FLAT_CATEGORY]
    shapes = {r.id: r for r in ShapeDataset(root, "all")}
    assert sorted(shapes) == sorted(e["id"] for e in index["shapes"]) and len(shapes) == 9

    # a mesh: normalized into the cube and sampled exactly as poclab does for any mesh
    entry = next(e for e in index["shapes"] if e["source"] == "boxes/b1.ply")
    mesh, _ = normalize_mesh(load_mesh(source / "boxes" / "b1.ply"))
    np.testing.assert_array_equal(shapes[entry["id"]].sdf, mesh_to_sdf(mesh, RES).astype(np.float32))
    np.testing.assert_allclose(shapes[entry["id"]].vertices, mesh.vertices, atol=1e-6)

    # a sphere of any radius becomes radius 0.95 at the origin: its SDF is |x| - 0.95 up to the facets
    entry = next(e for e in index["shapes"] if e["source"] == "Balls/s2.stl")
    analytic = np.linalg.norm(grid_points(RES), axis=-1).reshape((RES,) * 3) - 0.95
    assert np.abs(shapes[entry["id"]].sdf - analytic).max() < 0.5 * voxel_size(RES)

    # an SDF file is taken as it is; its mesh is its zero level
    entry = next(e for e in index["shapes"] if e["source"] == "boxes/grid.npz")
    record = shapes[entry["id"]]
    box, _ = normalize_mesh(trimesh.creation.box(extents=(1.0, 2.0, 1.0)))
    np.testing.assert_array_equal(record.sdf, mesh_to_sdf(box, RES))
    assert len(record.faces) > 0 and np.abs(record.vertices).max() <= 1.0

    # splits are the procedural set's rule, per category and rank
    for e in index["shapes"]:
        category, rank = e["id"].rsplit("-", 1)
        assert e["category"] == category and e["split"] == shape_split(3, category, int(rank), (0.8, 0.1, 0.1))


def test_same_inputs_give_the_same_files_and_a_rerun_rebuilds_only_what_changed(source, tmp_path):
    a = build_mesh_dataset(source, tmp_path / "a", resolution=RES, progress=False)
    b = build_mesh_dataset(source, tmp_path / "b", resolution=RES, progress=False)
    for path in sorted((a / "shapes").iterdir()):
        with np.load(path) as x, np.load(b / "shapes" / path.name) as y:
            assert x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files)
    assert json.loads((a / "index.json").read_text()) == json.loads((b / "index.json").read_text())

    files = sorted((a / "shapes").iterdir())
    for path in files:
        os.utime(path, (1, 1))  # mark every file old: a rebuilt file gets a new mtime
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(source / "torus.obj")  # one source changes
    files[0].unlink()  # one shape file is lost
    (a / "index.json").write_text(json.dumps({**read_index(a), "complete": False}))  # as if interrupted
    build_mesh_dataset(source, a, resolution=RES, progress=False)
    rebuilt = {p.name for p in (a / "shapes").iterdir() if p.stat().st_mtime > 1}
    assert rebuilt == {files[0].name, f"{FLAT_CATEGORY}-000000.npz"}
    assert read_index(a)["complete"]


def test_a_new_category_folder_is_added_and_a_removed_file_leaves(source, tmp_path):
    root = build_mesh_dataset(source, tmp_path / "data", resolution=RES, progress=False)
    (source / "rings").mkdir()
    trimesh.creation.torus(1.0, 0.2).export(source / "rings" / "r0.obj")
    (source / "torus.obj").unlink()
    build_mesh_dataset(source, root, resolution=RES, progress=False)
    index = read_index(root)
    assert index["categories"] == ["balls", "boxes", "rings"]
    assert sorted(p.name for p in (root / "shapes").iterdir()) == sorted(Path(e["file"]).name for e in index["shapes"])


def test_bad_sources_and_outputs_raise_one_clear_error(source, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="holds no mesh or SDF file"):
        build_mesh_dataset(tmp_path / "empty", tmp_path / "out", progress=False)
    with pytest.raises(DatasetError, match="not a directory"):
        build_mesh_dataset(tmp_path / "missing", tmp_path / "out", progress=False)
    with pytest.raises(DatasetError, match="inside the source folder"):
        build_mesh_dataset(source, source / "data", resolution=RES, progress=False)
    with pytest.raises(DatasetError, match="an SDF of 16\\^3, not 32\\^3"):
        build_mesh_dataset(source, tmp_path / "out32", resolution=32, progress=False)
    (source / "boxes" / "grid.npz").unlink()
    (source / "boxes" / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(DatasetError, match="broken.obj.*fix or remove that file"):
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, progress=False)
    with pytest.raises(DatasetError, match="sign method"):
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, sign="parity", progress=False)
    with pytest.raises(DatasetError, match="other settings"):
        (source / "boxes" / "broken.obj").unlink()
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, progress=False)
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, seed=1, progress=False)


def test_reading_a_mesh_folder_as_a_data_set_says_how_to_make_one(source):
    with pytest.raises(DatasetError, match="poclab dataset meshes"):
        open_split(source, "train", RES)


def test_train_and_evaluate_take_a_mesh_folder_as_data(source, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path / "cache"))
    assert main(["train", "vae", "--data", str(source), "--steps", "1", "--quiet"]) == 2  # the 16^3 SDF file
    assert "an SDF of 16^3, not 64^3" in capsys.readouterr().err
    (source / "boxes" / "grid.npz").unlink()
    run = tmp_path / "run"
    assert main(["train", "vae", "--data", str(source), "--steps", "2", "--batch", "4", "--out", str(run),
                 "--threads", "1", "--quiet"]) == 0
    built = files_dataset_dir(source, 64)
    assert f"using the data set made of them in {built}" in capsys.readouterr().err
    assert built.parent == tmp_path / "cache" and len(ShapeDataset(built, "all")) == 8
    assert main(["evaluate", "--data", str(source), "--vae", str(run / "pvae.pt"), "--vae-only", "--split", "train",
                 "--limit", "1", "--points", "500"]) == 0


def test_cli_builds_it_and_training_reads_it(source, tmp_path, capsys):
    out = tmp_path / "data"
    (source / "boxes" / "grid.npz").unlink()  # a 16^3 grid; the tiny preset works at 64^3
    assert main(["dataset", "meshes", str(source), "--out", str(out), "-r", "64", "--splits", "1,0,0",
                 "--no-progress"]) == 0
    assert "8 shapes at 64^3 (8 train, 0 val, 0 test)" in capsys.readouterr().out
    assert main(["dataset", "info", str(out)]) == 0
    assert "from your files" in capsys.readouterr().out
    assert len(open_split(out, "train", 64)) == 8
    run = tmp_path / "run"
    assert main(["train", "vae", "--data", str(out), "--steps", "2", "--batch", "4", "--out", str(run),
                 "--threads", "1", "--quiet"]) == 0
    assert (run / "pvae.pt").is_file()
