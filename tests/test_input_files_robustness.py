"""Damaged or hand-made input files (data set indexes, SDF files, checkpoints, latent caches) and bad split
fractions: each is refused with one PoclabError line, or, for a cache, computed again; never a traceback."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from completion_helpers import Record, save_small_models, small_config, sphere_grid
from poclab.cli import main
from poclab.data.dataset import ShapeDataset, build_dataset, read_index
from poclab.errors import CheckpointError, DatasetError, SDFError
from poclab.geometry.grid import Normalization
from poclab.geometry.sdf import check_sdf_grid, load_sdf_npz, save_sdf_npz
from poclab.models.checkpoint import default_checkpoint, load_checkpoint
from poclab.train import latent_cache
from poclab.train.latent_cache import build_latent_cache


def _one_error_line(capsys) -> str:
    """The stderr of a command that failed on bad input: exactly one `poclab: error:` line, no traceback."""
    err = capsys.readouterr().err
    assert err.startswith("poclab: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


# --- split fractions -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("splits", ["nan,0.5,0.5", "0.5,nan,0.5", "inf,-inf,1"])
def test_non_finite_split_fractions_are_refused_by_both_builders(splits, tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["dataset", "synthetic", "--out", str(out), "--count", "3", "-r", "16", "--splits", splits,
                 "--no-progress"]) == 2
    assert "finite" in _one_error_line(capsys) and not out.exists()  # refused before anything is written
    source = tmp_path / "meshes"
    source.mkdir()
    assert main(["dataset", "meshes", str(source), "--out", str(tmp_path / "from-files"), "-r", "16",
                 "--splits", splits, "--no-progress"]) == 2
    assert "finite" in _one_error_line(capsys)
    with pytest.raises(DatasetError, match="finite"):
        build_dataset(out, 3, resolution=16, splits=(float("nan"), 0.5, 0.5), progress=False)


def test_the_splits_error_states_that_train_must_be_positive(tmp_path):
    # 0,0,1 is three fractions >= 0 summing to 1: the message must name the rule it breaks
    with pytest.raises(DatasetError, match=r"train > 0"):
        build_dataset(tmp_path / "ds", 3, resolution=16, splits=(0.0, 0.0, 1.0), progress=False)
    with pytest.raises(DatasetError, match=r"must be three finite fractions"):
        build_dataset(tmp_path / "ds", 3, resolution=16, splits=("a", 0.5, 0.5), progress=False)


# --- data set index --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_dataset(built_dataset) -> Path:
    """Shared, read only: each test copies it before damaging its index."""
    return built_dataset(2, 16, categories=("vase",), splits=(0.5, 0.0, 0.5))


def _without(key):
    return lambda index: index.pop(key)


def _set(key, value):
    return lambda index: index.__setitem__(key, value)


DAMAGES = {
    "no shapes": (_without("shapes"), "no 'shapes'"),
    "no categories": (_without("categories"), "no 'categories'"),
    "empty categories": (_set("categories", []), "'categories' is not a non-empty list"),
    "no count": (_without("count"), "no 'count'"),
    "shapes a string": (_set("shapes", "zzz"), "'shapes' is a str"),
    "entry without category": (lambda index: index["shapes"][1].pop("category"), "shape entry 1 has no 'category'"),
    "entry a number": (lambda index: index["shapes"].__setitem__(0, 3), "shape entry 0 is not a mapping"),
    "resolution a string": (_set("resolution", "16"), "'resolution' '16' is not a positive integer"),
    "complete a string": (_set("complete", "yes"), "'complete' 'yes' is not true or false"),
}


@pytest.mark.parametrize("damage", DAMAGES, ids=list(DAMAGES))
def test_a_damaged_index_is_refused_by_every_reader(damage, small_dataset, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(small_dataset, root)
    change, detail = DAMAGES[damage]
    index = json.loads((root / "index.json").read_text())
    change(index)
    (root / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError) as refused:
        read_index(root)
    message = str(refused.value)
    assert message.startswith(f"{root / 'index.json'} is damaged (") and detail in message
    assert message.endswith(f"; delete {root} and rebuild it")
    with pytest.raises(DatasetError, match="is damaged"):
        ShapeDataset(root, "all")  # what evaluate --data and train --data open
    assert main(["dataset", "info", str(root)]) == 2
    assert "is damaged" in _one_error_line(capsys)


def test_the_intact_index_copy_still_reads(small_dataset, tmp_path, capsys):
    # the damage above is what fails, not the copy: the same copy, undamaged, reads and lists its shapes
    shutil.copytree(small_dataset, tmp_path / "ds")
    assert len(ShapeDataset(tmp_path / "ds", "all")) == 2
    assert main(["dataset", "info", str(tmp_path / "ds")]) == 0 and "2 shapes, complete" in capsys.readouterr().out


# --- SDF files -------------------------------------------------------------------------------------------------


def _sdf_file(path: Path, **changes) -> Path:
    """An SDF file as `poclab sdf` writes it (with a normalization), with some of its arrays replaced."""
    save_sdf_npz(path, sphere_grid(16, 0.5), Normalization(center=(0.0, 1.0, 2.0), scale=0.5))
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    np.savez(path, **{**arrays, **changes})
    return path


@pytest.mark.parametrize("changes, message", [
    ({"scale": np.array("x")}, "'scale' must be one positive number"),
    ({"scale": np.array(np.inf)}, "'scale' must be one positive number"),
    ({"scale": np.array([1.0, 2.0])}, "'scale' must be one positive number"),
    ({"center": np.array(["a", "b", "c"])}, "'center' must be 3 finite numbers"),
    ({"resolution": np.array("abc")}, "'resolution' must be one whole number, got 'abc'"),
    ({"resolution": np.array([64, 64])}, r"'resolution' must be one whole number, got \[64, 64\]"),
    ({"resolution": np.array(16.5)}, "'resolution' must be one whole number"),
], ids=["scale-text", "scale-inf", "scale-two", "center-text", "resolution-text", "resolution-list",
        "resolution-fraction"])
def test_malformed_sdf_file_fields_raise_sdf_errors(changes, message, tmp_path):
    with pytest.raises(SDFError, match=message):
        load_sdf_npz(_sdf_file(tmp_path / "shape.npz", **changes))


def test_an_sdf_file_with_plain_fields_still_loads(tmp_path):
    # a resolution written as a float64 by another tool is still one whole number
    grid, normalization = load_sdf_npz(_sdf_file(tmp_path / "shape.npz", resolution=np.float64(16)))
    assert grid.shape == (16, 16, 16) and normalization == Normalization(center=(0.0, 1.0, 2.0), scale=0.5)


def test_a_float64_grid_beyond_float32_range_is_refused(tmp_path):
    grid = sphere_grid(16, 0.5).astype(np.float64)
    grid[0, 0, 0] = 1e300  # finite in float64, inf once stored as the float32 every reader gets
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the error, not numpy's overflow warning, reports it
        with pytest.raises(SDFError, match="NaN or infinite"):
            check_sdf_grid(grid)
    np.savez(tmp_path / "big.npz", sdf=grid)
    with pytest.raises(SDFError, match="NaN or infinite"):
        load_sdf_npz(tmp_path / "big.npz")


# --- checkpoints -----------------------------------------------------------------------------------------------


def _altered_checkpoint(path: Path, **changes) -> Path:
    """The shipped tiny SLT with some fields replaced, saved to ``path`` (the shipped file is only read)."""
    payload = torch.load(default_checkpoint("slt"), map_location="cpu", weights_only=True)
    torch.save({**payload, **changes}, path)
    return path


@pytest.mark.parametrize("changes, message", [
    ({"step": "abc"}, r"is damaged \(step 'abc' is not a count of optimizer steps\)"),
    ({"step": -1}, r"is damaged \(step -1"),
    ({"model": "abc"}, r"is damaged \(model is not a state dict of named tensors\)"),
    ({"model": {"weight": "abc"}}, r"is damaged \(model is not a state dict of named tensors\)"),
    ({"extra": "abc"}, r"is damaged \(extra is a str, not a mapping\)"),
    ({"optimizer": "abc"}, r"is damaged \(optimizer is a str"),
    ({"config": "abc"}, r"is damaged \(config is a str"),
    ({"kind": "vae"}, r"is damaged \(kind 'vae' is none of pvae, slt, sampler\)"),
    ({"format_version": "1"}, r"format version '1', which no poclab writes; it is damaged or not a poclab"),
    ({"format_version": 0}, r"format version 0, which no poclab writes"),
    ({"format_version": True}, r"format version True, which no poclab writes"),
], ids=["step-text", "step-negative", "model-text", "model-values", "extra-text", "optimizer-text", "config-text",
        "kind-unknown", "version-text", "version-zero", "version-bool"])
def test_a_checkpoint_with_a_malformed_field_is_refused(changes, message, tmp_path):
    path = _altered_checkpoint(tmp_path / "slt.pt", **changes)
    with pytest.raises(CheckpointError, match=message) as refused:
        load_checkpoint(path, "slt")
    assert "upgrade poclab" not in str(refused.value)


def test_a_malformed_checkpoint_field_is_one_error_line_in_the_cli(tmp_path, capsys):
    path = _altered_checkpoint(tmp_path / "slt.pt", extra="abc")
    assert main(["export", str(path), "--out", str(tmp_path / "out.pt")]) == 2
    assert "is damaged" in _one_error_line(capsys) and not (tmp_path / "out.pt").exists()


def test_the_unaltered_checkpoint_copy_loads_and_a_newer_version_asks_for_an_upgrade(tmp_path):
    assert load_checkpoint(_altered_checkpoint(tmp_path / "same.pt"), "slt").step >= 0
    with pytest.raises(CheckpointError, match="upgrade poclab"):
        load_checkpoint(_altered_checkpoint(tmp_path / "newer.pt", format_version=2), "slt")


# --- latent cache ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    """Three spheres, a small P-VAE and their latents computed once: (records, P-VAE path, latents)."""
    directory = tmp_path_factory.mktemp("latents")
    pvae, _ = save_small_models(directory)
    records = [Record(f"s{i}", sphere_grid(32, r)) for i, r in enumerate((0.4, 0.55, 0.7))]
    latents = build_latent_cache(records, pvae, small_config(), directory / "first", progress=False)
    return records, pvae, latents


def _write_text(path: Path) -> None:
    path.write_text("not an array\n")


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:200])


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _wrong_shape(path: Path) -> None:
    np.save(path, np.zeros((1, 2, 3), np.float32))


def _wrong_dtype(path: Path) -> None:
    np.save(path, np.load(path).astype(np.float64))


def _npz(path: Path) -> None:
    with open(path, "wb") as handle:
        np.savez(handle, latents=np.zeros(3))


DAMAGED_CACHES = {"text": _write_text, "truncated": _truncate, "empty": _empty, "wrong-shape": _wrong_shape,
                  "float64": _wrong_dtype, "npz": _npz}


@pytest.mark.parametrize("damage", DAMAGED_CACHES)
def test_a_damaged_latent_cache_is_computed_again(damage, cached, tmp_path, capsys):
    records, pvae, latents = cached
    cache = tmp_path / "cache"
    build_latent_cache(records, pvae, small_config(), cache, progress=False)
    (final,) = cache.glob("latents-*.npy")
    DAMAGED_CACHES[damage](final)
    capsys.readouterr()
    again = build_latent_cache(records, pvae, small_config(), cache, progress=False)
    np.testing.assert_array_equal(again, latents)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"latent cache file {final}" in err and "computing it again" in err, err
    np.testing.assert_array_equal(np.load(final), latents)  # repaired on disk, so the next run reads it
    build_latent_cache(records, pvae, small_config(), cache, progress=False)
    assert capsys.readouterr().err == ""


def test_a_damaged_part_of_an_interrupted_latent_cache_is_computed_again(cached, tmp_path, capsys, monkeypatch):
    records, pvae, latents = cached
    cache = tmp_path / "cache"
    monkeypatch.setattr(latent_cache, "CHUNK_SHAPES", 2)  # two parts: shapes 0-1 and shape 2
    build_latent_cache(records, pvae, small_config(), cache, progress=False)
    (final,) = cache.glob("latents-*.npy")
    parts = final.with_suffix(".parts")
    parts.mkdir()  # as a run killed before it joined the parts leaves them, one of them truncated
    np.save(parts / "000000.npy", latents[:2])
    (parts / "000002.npy").write_bytes((parts / "000000.npy").read_bytes()[:100])
    final.unlink()
    capsys.readouterr()
    np.testing.assert_array_equal(build_latent_cache(records, pvae, small_config(), cache, progress=False), latents)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "000002.npy is unreadable" in err, err
    assert not parts.exists()


def test_latent_cache_writes_are_flushed_and_leave_no_temporary_file(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or real_fsync(fd))
    latent_cache._atomic_save(tmp_path / "latents-k.npy", np.ones((1, 2, 3), np.float32))
    assert synced and np.load(tmp_path / "latents-k.npy").shape == (1, 2, 3)

    def fail(handle, array):
        handle.write(b"\x93NUMPY half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", fail)
    with pytest.raises(OSError, match="No space left"):
        latent_cache._atomic_save(tmp_path / "latents-k.npy", np.zeros((1, 2, 3), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latents-k.npy"]  # the old file, no temporary one
    np.testing.assert_array_equal(np.load(tmp_path / "latents-k.npy"), np.ones((1, 2, 3), np.float32))
