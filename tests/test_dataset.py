"""The on-disk shape data set: determinism, resuming, splits, SDF sign, loading, caching and the CLI."""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from poclab.cli import main
from poclab.data import dataset
from poclab.data.dataset import (SPLITS, ShapeDataset, build_dataset, default_dataset_dir, ensure_dataset,
                                 read_index, shape_split)
from poclab.data.shapes import CATEGORIES, make_shape
from poclab.errors import DatasetError
from poclab.geometry.grid import grid_points, voxel_size

COUNT, RES, SEED = 16, 16, 7


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    return build_dataset(tmp_path_factory.mktemp("ref") / "ds", COUNT, resolution=RES, seed=SEED, progress=False)


def _contents(root: Path) -> dict:
    """Everything a build leaves, file by file (the index and every array)."""
    out = {"index.json": json.loads((root / "index.json").read_text())}
    for path in sorted((root / "shapes").iterdir()):
        with np.load(path) as data:
            out[path.name] = {k: data[k] for k in data.files}
    return out


def _assert_same_build(a: Path, b: Path) -> None:
    ca, cb = _contents(a), _contents(b)
    assert ca.keys() == cb.keys()
    assert ca["index.json"] == cb["index.json"]
    for name in ca:
        if name != "index.json":
            for key in ca[name]:
                np.testing.assert_array_equal(ca[name][key], cb[name][key], err_msg=f"{name}:{key}")


def _no_tmp_files(root: Path) -> bool:
    return not [p for p in root.rglob("*") if p.name.endswith(".tmp")]


def test_index_describes_every_shape(reference):
    index = read_index(reference)
    assert index["complete"] and index["count"] == COUNT and index["resolution"] == RES and index["seed"] == SEED
    assert [e["category"] for e in index["shapes"]] == [CATEGORIES[i % len(CATEGORIES)] for i in range(COUNT)]
    assert len({e["id"] for e in index["shapes"]}) == COUNT
    for entry in index["shapes"]:
        with np.load(reference / entry["file"]) as data:
            assert data["sdf"].shape == (RES,) * 3 and data["sdf"].dtype == np.float32
            assert data["vertices"].dtype == np.float32 and data["faces"].dtype == np.int32
            assert str(data["category"]) == entry["category"] and len(data["faces"]) == entry["n_faces"]
    assert _no_tmp_files(reference)


def test_build_is_deterministic(reference, tmp_path):
    _assert_same_build(reference, build_dataset(tmp_path / "again", COUNT, resolution=RES, seed=SEED, progress=False))


def test_parallel_build_writes_the_same_files(reference, tmp_path):
    # Two worker processes, and a directory already holding the first shapes: growing it in parallel must give
    # exactly the serial build.
    partial = build_dataset(tmp_path / "grown", 3, resolution=RES, seed=SEED, progress=False)
    _assert_same_build(reference, build_dataset(partial, COUNT, resolution=RES, seed=SEED, progress=False, workers=2))


def test_workers_must_be_a_positive_integer(tmp_path):
    with pytest.raises(DatasetError, match="workers must be a positive integer"):
        build_dataset(tmp_path / "ds", 2, resolution=RES, progress=False, workers=0)


def test_shapes_do_not_depend_on_count(reference, tmp_path):
    small = build_dataset(tmp_path / "small", 5, resolution=RES, seed=SEED, progress=False)
    assert read_index(small)["shapes"] == read_index(reference)["shapes"][:5]
    first = ShapeDataset(small, "all")[4]
    np.testing.assert_array_equal(first.sdf, ShapeDataset(reference, "all")[4].sdf)


def test_interrupted_build_resumes_to_the_same_result(reference, tmp_path, monkeypatch):
    write_shape, calls = dataset._write_shape, []

    def crash_on_sixth(*args, **kwargs):
        calls.append(1)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return write_shape(*args, **kwargs)

    monkeypatch.setattr(dataset, "_write_shape", crash_on_sixth)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(tmp_path / "ds", COUNT, resolution=RES, seed=SEED, progress=False)
    assert not read_index(tmp_path / "ds")["complete"] and _no_tmp_files(tmp_path / "ds")
    with pytest.raises(DatasetError, match="interrupted"):
        ShapeDataset(tmp_path / "ds")
    rebuilt = []
    monkeypatch.setattr(dataset, "_write_shape", lambda *a, **k: rebuilt.append(1) or write_shape(*a, **k))
    _assert_same_build(reference, build_dataset(tmp_path / "ds", COUNT, resolution=RES, seed=SEED, progress=False))
    assert len(rebuilt) == COUNT - 5  # the five finished shapes were kept


def test_lost_index_and_damaged_shape_are_rebuilt(reference, tmp_path):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(reference, copy)
    (copy / "index.json").unlink()
    damaged = copy / read_index(reference)["shapes"][3]["file"]
    damaged.write_bytes(damaged.read_bytes()[:100])  # a truncated file, as a crash of a non-atomic writer would leave
    (copy / "shapes" / ".000001-table.npz.123.tmp").write_bytes(b"junk")  # left by a killed process
    _assert_same_build(reference, build_dataset(copy, COUNT, resolution=RES, seed=SEED, progress=False))
    assert _no_tmp_files(copy)


def test_other_settings_or_foreign_directory_are_refused(reference, tmp_path):
    with pytest.raises(DatasetError, match=r"other settings \(resolution=16.*pick another --out"):
        build_dataset(reference, COUNT, resolution=32, seed=SEED, progress=False)
    with pytest.raises(DatasetError, match="seed=7"):
        build_dataset(reference, COUNT, resolution=RES, seed=8, progress=False)
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not a poclab data set"):
        build_dataset(tmp_path, 4, resolution=RES, progress=False)
    with pytest.raises(DatasetError, match="holds no data set"):
        ShapeDataset(tmp_path / "missing")
    for bad in (dict(count=0), dict(count=4, splits=(0.5, 0.1, 0.1)), dict(count=4, categories=("chair", "sofa"))):
        with pytest.raises(DatasetError):
            build_dataset(tmp_path / "new", **{"resolution": RES, "progress": False, **bad})


def test_splits_are_disjoint_and_stratified_by_category(reference):
    ids = {s: {r.id for r in ShapeDataset(reference, s)} for s in SPLITS}
    assert not (ids["train"] & ids["val"]) and not (ids["train"] & ids["test"]) and not (ids["val"] & ids["test"])
    assert set().union(*ids.values()) == {e["id"] for e in read_index(reference)["shapes"]}
    # Per category, every block of 20 ranks holds exactly 16 / 2 / 2; the blocks differ (they are shuffled).
    for category in CATEGORIES:
        labels = [shape_split(SEED, category, rank, (0.8, 0.1, 0.1)) for rank in range(100)]
        for block in range(5):
            counts = collections.Counter(labels[20 * block: 20 * block + 20])
            assert counts == {"train": 16, "val": 2, "test": 2}
        assert len({tuple(labels[20 * b: 20 * b + 20]) for b in range(5)}) > 1
    uneven = collections.Counter(shape_split(0, "vase", r, (0.7, 0.0, 0.3)) for r in range(40))
    assert uneven == {"train": 28, "test": 12}


def test_stored_sdf_sign_agrees_with_the_mesh(reference):
    points = grid_points(RES)
    rng = np.random.default_rng(0)
    for record in list(ShapeDataset(reference, "all"))[:4]:
        sdf = record.sdf.ravel()
        far = np.flatnonzero(np.abs(sdf) > 0.5 * voxel_size(RES))  # skip samples on the surface itself
        pick = rng.choice(far, size=300, replace=False)
        inside = record.mesh().contains(points[pick])
        np.testing.assert_array_equal(sdf[pick] < 0, inside)
        assert (sdf < 0).any() and (sdf > 0).any()


def test_records_carry_the_generated_mesh(reference):
    records = ShapeDataset(reference, "all", categories=["mug", "chair"])
    assert [r.category for r in records] == ["chair", "mug", "chair", "mug"]
    record = records[1]
    mesh = record.mesh()
    assert mesh.is_watertight
    index = int(record.id.split("-")[0])
    source = make_shape("mug", dataset.shape_seed(SEED, index))
    np.testing.assert_allclose(mesh.vertices, source.vertices, atol=1e-6)
    with pytest.raises(DatasetError, match="no shapes of"):
        chairs = build_dataset(reference.parent / "chairs", 1, resolution=RES, categories=("chair",), progress=False)
        ShapeDataset(chairs, "all", ["mug"])
    with pytest.raises(DatasetError, match="unknown split"):
        ShapeDataset(reference, "holdout")


def test_ensure_dataset_builds_once_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path))
    assert default_dataset_dir(RES, 1) == tmp_path / "shapes-r16-s1"
    path = ensure_dataset(count=3, resolution=RES, seed=1, progress=False)
    assert path == default_dataset_dir(RES, 1) and read_index(path)["complete"]

    def no_rebuild(*args, **kwargs):
        raise AssertionError("a complete cached data set was rebuilt")

    monkeypatch.setattr(dataset, "build_dataset", no_rebuild)
    assert ensure_dataset(count=3, resolution=RES, seed=1) == path


def test_cli_builds_and_describes(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["dataset", "synthetic", "--out", str(out), "--count", "3", "-r", str(RES), "--seed", "2",
            "--categories", "vase,airplane", "--no-progress"]
    assert main(args) == 0
    summary = capsys.readouterr().out
    assert "3 shapes at 16^3" in summary and "train" in summary
    assert main(["dataset", "info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "3 shapes, complete" in info and "airplane" in info and "chair" not in info
    assert main(["dataset", "synthetic", "--out", str(out), "--count", "3", "-r", "32", "--no-progress"]) == 2
    assert "poclab: error:" in capsys.readouterr().err


def test_cli_refuses_a_resolution_no_model_takes_before_building(tmp_path, capsys):
    out = tmp_path / "r15"
    assert main(["dataset", "synthetic", "--out", str(out), "--count", "4", "-r", "15", "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert error == "poclab: error: resolution 15 is not a positive multiple of the tile size 16; use e.g. 64\n"
    assert not out.exists()
    assert main(["dataset", "synthetic", "--out", str(out), "--count", "4", "-r", "24", "--no-progress"]) == 2
    assert "tile size 16" in capsys.readouterr().err and not out.exists()


def _children(pid: int) -> set[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the process ended while we looked
        if int(fields[1]) == pid:
            found.add(int(stat.parent.name))
    return found


@pytest.mark.slow  # a 200-shape build in a subprocess with its worker pool, stopped part way
@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the process table from Linux /proc")
def test_sigterm_stops_the_worker_pool_and_keeps_the_shapes_built(tmp_path):
    out = tmp_path / "ds"
    command = [sys.executable, "-m", "poclab", "dataset", "synthetic", "--out", str(out), "--count", "200",
               "-r", str(RES), "--seed", str(SEED), "--workers", "2", "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while not list((out / "shapes").glob("*.npz")) and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.2)
        workers = _children(process.pid)
        assert process.poll() is None and len(workers) >= 2, "the build should be running with its worker pool"
        process.send_signal(signal.SIGTERM)
        # stdout and stderr reach end-of-file only once every process holding them (the workers too) has exited
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
        deadline = time.monotonic() + 30  # an exited worker stays in /proc until its new parent reaps it
        while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() for pid in workers):
            time.sleep(0.2)
        alive = [pid for pid in workers if Path(f"/proc/{pid}").exists()]
        for pid in alive:
            os.kill(pid, signal.SIGKILL)
    assert not alive, "worker processes outlived the terminated build"
    assert process.returncode == 128 + signal.SIGTERM
    assert "terminated; work written so far is kept" in stderr and "Traceback" not in stderr
    built = sorted((out / "shapes").glob("*.npz"))
    assert 0 < len(built) < 200 and not list(out.glob("**/.*.tmp"))
    index = read_index(out)
    assert not index.get("complete", True)


def test_the_cli_tile_size_divides_every_presets_tiles():
    import math

    from poclab.cli.dataset_cmd import TILE_SIZE
    from poclab.models.config import PRESETS

    assert TILE_SIZE == math.gcd(*(config.tile_size for config in PRESETS.values()))


def test_cli_info_without_a_directory_describes_the_embedded_set(tmp_path, capsys, monkeypatch):
    from poclab.data.dataset import default_dataset_dir

    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path / "cache"))
    assert main(["dataset", "info"]) == 2  # not built yet: it says where it would be, and builds nothing
    err = capsys.readouterr().err
    assert str(default_dataset_dir(64)) in err and "holds no data set" in err
    assert not default_dataset_dir(64).exists()
    args = ["dataset", "synthetic", "--out", str(default_dataset_dir(64)), "--count", "2", "-r", "64",
            "--categories", "vase", "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(["dataset", "info"]) == 0
    assert f"{default_dataset_dir(64)}: 2 shapes, complete" in capsys.readouterr().out


def test_open_split_names_a_file_or_a_missing_directory(tmp_path):
    from poclab.data.dataset import open_split

    mesh_file = tmp_path / "u.obj"
    mesh_file.write_text("v 0 0 0\n")
    with pytest.raises(DatasetError, match="u.obj is a file, not a data set directory"):
        open_split(mesh_file, "train", 64)
    with pytest.raises(DatasetError, match="absent does not exist"):
        open_split(tmp_path / "absent", "train", 64)
