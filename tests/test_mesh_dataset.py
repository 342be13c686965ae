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

    files = {e["source"]: a / e["file"] for e in read_index(a)["shapes"]}
    for path in files.values():
        os.utime(path, (1, 1))  # mark every file old: a rebuilt file gets a new mtime
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(source / "torus.obj")  # one source changes
    trimesh.creation.icosphere(subdivisions=2).export(source / "Balls" / "a_first.stl")  # one comes first in its folder
    files["boxes/b1.ply"].unlink()  # one shape file is lost
    (a / "index.json").write_text(json.dumps({**read_index(a), "complete": False}))  # as if interrupted
    build_mesh_dataset(source, a, resolution=RES, progress=False)
    index = read_index(a)
    rebuilt = {e["source"] for e in index["shapes"] if (a / e["file"]).stat().st_mtime > 1}
    assert rebuilt == {"boxes/b1.ply", "torus.obj", "Balls/a_first.stl"} and index["complete"]
    # the new file takes rank 0 of its category: the others' ids move, their files stay
    assert [e["id"] for e in index["shapes"] if e["category"] == "balls"] == [f"balls-{k:06d}" for k in range(4)]
    assert index["shapes"][0]["source"] == "Balls/a_first.stl"
    assert build_mesh_dataset(source, a, resolution=RES, progress=False) == a  # up to date: nothing rewritten
    assert all((a / e["file"]).stat().st_mtime <= (a / "index.json").stat().st_mtime for e in index["shapes"])


def test_foreign_files_in_the_output_and_overlapping_folders_are_left_alone(source, tmp_path):
    root = build_mesh_dataset(source, tmp_path / "data", resolution=RES, progress=False)
    foreign = root / "shapes" / "notes-0000000000000000.npz"
    np.savez(foreign, sdf=np.zeros((2, 2, 2)))
    (source / "torus.obj").unlink()
    build_mesh_dataset(source, root, resolution=RES, progress=False)
    assert foreign.is_file() and len(list((root / "shapes").glob("shape-*.npz"))) == 0
    precious = source / "boxes" / "precious.npz"
    save_sdf_npz(precious, np.ones((RES,) * 3, np.float32))
    for out in (source, source / "sub", source.parent):  # the same folder, inside it, around it
        with pytest.raises(DatasetError, match="overlap"):
            build_mesh_dataset(source / "boxes" if out == source.parent else source, out, resolution=RES,
                               progress=False)
    assert precious.is_file()


def test_categories_that_collide_are_refused_and_data_sets_and_links_handled(source, tmp_path):
    (source / "balls").mkdir()  # next to "Balls": the same category
    trimesh.creation.icosphere().export(source / "balls" / "x.obj")
    with pytest.raises(DatasetError, match="'Balls' and folder 'balls' both become category 'balls'"):
        find_sources(source)
    (source / "balls" / "x.obj").unlink()
    (source / "balls").rmdir()
    (source / "shape").mkdir()  # the files directly in the folder are category "shape" already
    trimesh.creation.icosphere().export(source / "shape" / "x.obj")
    with pytest.raises(DatasetError, match="folder 'shape' and files directly in the folder both become"):
        find_sources(source)
    (source / "shape" / "x.obj").unlink()
    (source / "shape").rmdir()
    linked = tmp_path / "elsewhere"
    linked.mkdir()
    trimesh.creation.icosphere().export(linked / "far.obj")
    (source / "linked").symlink_to(linked, target_is_directory=True)
    (source / "loop").symlink_to(source, target_is_directory=True)  # a loop is walked once
    built = build_mesh_dataset(source, tmp_path / "set", resolution=RES, progress=False)
    names = [p.as_posix() for p, _ in find_sources(source)]
    assert "linked/far.obj" in names and not any(n.startswith("loop/") for n in names)
    # a folder holding a built data set is not a source
    (tmp_path / "parent").mkdir()
    (tmp_path / "parent" / "built").symlink_to(built, target_is_directory=True)
    trimesh.creation.icosphere().export(tmp_path / "parent" / "one.obj")
    assert [p.as_posix() for p, _ in find_sources(tmp_path / "parent")] == ["one.obj"]


def test_a_mesh_with_no_inside_is_named_and_two_processes_build_one_directory(source, tmp_path):
    import multiprocessing

    trimesh.creation.annulus(0.5, 1.0, 0.01).export(source / "flat.obj")
    with pytest.raises(DatasetError, match="flat.obj: no grid sample is inside it.*--sign shell"):
        build_mesh_dataset(source, tmp_path / "flat", resolution=RES, progress=False)
    (source / "flat.obj").unlink()
    context = multiprocessing.get_context("spawn")
    with context.Pool(2) as pool:
        roots = pool.starmap(build_mesh_dataset, [(source, tmp_path / "shared", RES, 0, (0.8, 0.1, 0.1), "winding",
                                                   False)] * 2)
    assert roots == [tmp_path / "shared"] * 2 and read_index(roots[0])["complete"]
    assert len(ShapeDataset(roots[0], "all")) == 9


def test_a_build_starting_while_another_writes_its_first_index_goes_ahead(source, tmp_path):
    # The moment the two-process test above can hit: the other builder holds the lock and its first index is
    # still a temporary file. Waiting for the lock is right; refusing the folder as someone else's is not.
    root = tmp_path / "shared"
    root.mkdir()
    (root / ".index.json.k2v9a_1x.tmp").write_bytes(b'{"format": "poc')
    assert read_index(build_mesh_dataset(source, root, resolution=RES, progress=False))["complete"]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "index.json.tmp").write_text("not ours")  # not the name of a poclab write
    with pytest.raises(DatasetError, match="is not empty and is not a poclab data set"):
        build_mesh_dataset(source, foreign, resolution=RES, progress=False)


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
    with pytest.raises(DatasetError, match="overlap"):
        build_mesh_dataset(source, source / "data", resolution=RES, progress=False)
    with pytest.raises(DatasetError, match="an SDF of 16\\^3, not 32\\^3"):
        build_mesh_dataset(source, tmp_path / "out32", resolution=32, progress=False)
    (source / "boxes" / "grid.npz").unlink()
    (source / "boxes" / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(DatasetError, match="broken.obj.*fix or remove that file"):
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, progress=False)
    with pytest.raises(DatasetError, match="sign method"):
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, sign="parity", progress=False)
    (source / "boxes" / "broken.obj").unlink()
    build_mesh_dataset(source, tmp_path / "out", resolution=RES, progress=False)
    with pytest.raises(DatasetError, match="other settings"):
        build_mesh_dataset(source, tmp_path / "out", resolution=RES, seed=1, progress=False)


def test_an_update_with_bad_files_names_them_all_and_leaves_the_complete_set_usable(source, tmp_path, capsys):
    root = build_mesh_dataset(source, tmp_path / "data", resolution=RES, progress=False)
    before = (root / "index.json").read_text()
    shapes_before = sorted(p.name for p in (root / "shapes").iterdir())
    (source / "boxes" / "garbage.ply").write_bytes(b"ply\nnot a mesh at all\x00\x01")
    box = trimesh.creation.box()
    vertices = box.vertices.copy()
    vertices[0, 0] = np.nan
    trimesh.Trimesh(vertices, box.faces, process=False).export(source / "Balls" / "nan.obj")
    trimesh.creation.icosphere().export(source / "Balls" / "new.stl")  # good, and sorted before the bad ones
    # the Python API refuses them all at once (`poclab dataset meshes` skips and lists them: test_dataset_shards)
    with pytest.raises(DatasetError) as raised:
        build_mesh_dataset(source, root, resolution=RES, progress=False)
    error = str(raised.value)
    assert error.startswith("2 source files cannot be used (fix or remove them") and "\n" not in error and \
        "garbage.ply: not a readable PLY mesh" in error and "nan.obj: 1 vertices" in error
    # checked before anything was built: the index and the shapes are as they were
    assert (root / "index.json").read_text() == before
    assert sorted(p.name for p in (root / "shapes").iterdir()) == shapes_before
    assert main(["dataset", "info", str(root)]) == 0 and "9 shapes, complete" in capsys.readouterr().out
    assert len(open_split(root, "train", RES)) > 0

    # a mesh with no inside shows only once its SDF is computed, after new.stl was built: still complete
    (source / "boxes" / "garbage.ply").unlink()
    (source / "Balls" / "nan.obj").unlink()
    trimesh.creation.annulus(0.5, 1.0, 0.01).export(source / "flat.obj")
    with pytest.raises(DatasetError, match="flat.obj: no grid sample is inside it"):
        build_mesh_dataset(source, root, resolution=RES, progress=False)
    assert (root / "index.json").read_text() == before and len(ShapeDataset(root, "all")) == 9
    new_shape = next(root / "shapes" / p for p in os.listdir(root / "shapes") if p not in shapes_before)
    os.utime(new_shape, (1, 1))
    (source / "flat.obj").unlink()
    build_mesh_dataset(source, root, resolution=RES, progress=False)  # the update resumes: new.stl is kept
    index = read_index(root)
    assert index["complete"] and index["count"] == 10 and new_shape.stat().st_mtime == 1
    assert [e["file"] for e in index["shapes"] if e["source"] == "Balls/new.stl"] == [f"shapes/{new_shape.name}"]


def test_the_cli_refuses_a_resolution_no_model_takes(source, tmp_path, capsys):
    for resolution in ("30", "8", "0"):
        out = tmp_path / f"r{resolution}"
        assert main(["dataset", "meshes", str(source), "--out", str(out), "-r", resolution, "--no-progress"]) == 2
        assert f"resolution {resolution} is not a positive multiple of the tile size 16" in capsys.readouterr().err
        assert not out.exists()


def test_reading_a_mesh_folder_as_a_data_set_says_how_to_make_one(source):
    with pytest.raises(DatasetError, match="poclab dataset meshes"):
        open_split(source, "train", RES)


@pytest.mark.slow  # a 64^3 build of the folder, then training and evaluation through the CLI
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


@pytest.mark.slow  # a 64^3 build of the folder, then training through the CLI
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


@pytest.mark.slow  # a 64^3 build, then torchrun starts two training processes
def test_torchrun_runs_the_train_slt_command_on_two_gloo_processes(source, tmp_path, capsys):
    # The README's scale-out command, on two CPU processes: rank 0 builds the latent cache while rank 1 waits, the
    # global batch is split over the two, and only rank 0 writes the run and speaks.
    import subprocess
    import sys

    from poclab.models.checkpoint import load_checkpoint

    out, run = tmp_path / "data", tmp_path / "run"
    (source / "boxes" / "grid.npz").unlink()  # a 16^3 grid; the tiny preset works at 64^3
    assert main(["dataset", "meshes", str(source), "--out", str(out), "-r", "64", "--splits", "1,0,0",
                 "--no-progress"]) == 0
    capsys.readouterr()
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "poclab", "train", "slt", "--data", str(out), "--steps", "2", "--batch", "4", "--out", str(run),
               "--threads", "1", "--quiet"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("trained slt: 2 steps") == 1  # one line, from rank 0
    assert load_checkpoint(run / "slt.pt", "slt").step == 2
    assert (run / "log.csv").read_text().splitlines()[1].startswith("1,")  # the first step's row
