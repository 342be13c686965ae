"""The P-VAE's training tiles, built once per data set and cached on disk (paper section 3.1).

A bank holds, for every training shape, the ``(N/p)^3`` tiles of its own SDF grid (what the model sees when it
completes a shape) and ``surface_tiles`` random tiles near its surface from
:func:`~poclab.geometry.tile_sampling.sample_surface_tiles` (sides ``d ~ U[0.1, 1]``: scale augmentation, as in the
paper). All values are SDF / tile side, so one voxel is ``1/p`` whatever the tile.

On disk, in ``<cache>/tiles-<key>/``::

    parts/<index>.npz    one shape's tiles while the bank is being built (written atomically; a rerun skips them)
    values.npy           (M, p, p, p) float16, all tiles (read back memory-mapped)
    index.npz            shape (M,) int32 shape number, source (M,) int8 (0 grid, 1 surface), min_abs (M,) float32
    manifest.json        what the bank was built from, and the float16 rounding error that was measured

``key`` hashes the data set's identity and the build settings, so another data set or setting gets another bank.
float16 halves the size; its rounding error is at most 2^-11 relative (about 1e-4 voxel at the surface) and is
measured and recorded while building.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import trimesh
from tqdm.auto import tqdm

from poclab.errors import DatasetError
from poclab.geometry.tile_sampling import normalized_grid_tiles, sample_surface_tiles
from poclab.mapped_cache import reserved_memmap
from poclab.train.cache_keys import cache_key, dataset_fingerprint
from poclab.train.run_dir import NO_TRAINING_SHAPES

SOURCE_GRID, SOURCE_SURFACE = 0, 1


@dataclass(frozen=True)
class TileBankConfig:
    """What goes into a bank: tile size p, grid resolution N, surface tiles per shape, side range, seed."""

    tile_size: int
    resolution: int
    surface_tiles: int = 64
    side_range: tuple[float, float] = (0.1, 1.0)
    seed: int = 0


@dataclass(frozen=True)
class TileBank:
    """Training tiles: ``values`` (M, p, p, p) float16 in tile units; per tile ``shape``, ``source``, ``min_abs``."""

    values: np.ndarray
    shape: np.ndarray
    source: np.ndarray
    min_abs: np.ndarray
    directory: Path

    def __len__(self) -> int:
        return len(self.values)

    def sampling_weights(self, clamp: float | None, far_weight: float) -> np.ndarray:
        """(M,) weights: 1 for tiles with surface within ``clamp`` (tile units), ``far_weight`` for the rest.

        A far-field tile clamps to a constant (+clamp or -clamp): after a few such examples there is nothing left
        to learn from it, so it is drawn ``far_weight`` times as often as a tile that holds surface.
        """
        if clamp is None:
            return np.ones(len(self), dtype=np.float64)
        return np.where(self.min_abs <= clamp, 1.0, float(far_weight))

    def batch(self, indices: np.ndarray) -> np.ndarray:
        """(B, 1, p, p, p) float32 tiles at ``indices`` (sorted reads of the memory map, returned in given order)."""
        indices = np.asarray(indices, dtype=np.int64)
        order = np.argsort(indices, kind="stable")
        out = np.empty((len(indices), 1) + self.values.shape[1:], dtype=np.float32)
        out[order, 0] = self.values[indices[order]]
        return out


def shape_mesh(record) -> trimesh.Trimesh:
    """The record's surface as a trimesh (vertices are in cube coordinates, like its SDF)."""
    return trimesh.Trimesh(np.asarray(record.vertices, np.float64), np.asarray(record.faces, np.int64), process=False)


def _shape_tiles(record, config: TileBankConfig, index: int) -> tuple[np.ndarray, np.ndarray]:
    """One shape's tiles (K, p, p, p) float32 and their sources (K,) int8."""
    sdf = np.asarray(record.sdf, dtype=np.float32)
    if sdf.shape != (config.resolution,) * 3:
        raise DatasetError(
            f"shape {record.id} has an SDF grid of shape {sdf.shape}, expected {config.resolution}^3; "
            "rebuild the data set at the preset's resolution"
        )
    grid = normalized_grid_tiles(sdf, config.tile_size, config.resolution)
    parts, sources = [grid], [np.full(len(grid), SOURCE_GRID, np.int8)]
    if config.surface_tiles > 0:
        rng = np.random.default_rng([config.seed, index])
        batch = sample_surface_tiles(shape_mesh(record), config.surface_tiles, config.tile_size, rng, config.side_range)
        parts.append(batch.values)
        sources.append(np.full(config.surface_tiles, SOURCE_SURFACE, np.int8))
    return np.concatenate(parts), np.concatenate(sources)


def _atomic_save_npz(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def build_tile_bank(records: Sequence, config: TileBankConfig, cache_dir: str | os.PathLike, progress: bool = True,
                    fingerprint: str | None = None):
    """Build (or reopen) the bank of ``records`` under ``cache_dir``; resumable shape by shape. Returns a TileBank.

    ``fingerprint`` is ``dataset_fingerprint(records)`` when the caller has it already (it hashes every shape).
    """
    if len(records) == 0:
        raise DatasetError(NO_TRAINING_SHAPES)
    fingerprint = fingerprint or dataset_fingerprint(records)
    settings = {"fingerprint": fingerprint, **asdict(config)}
    directory = Path(cache_dir) / f"tiles-{cache_key(settings)}"
    if (directory / "manifest.json").is_file():
        return open_tile_bank(directory)
    parts = directory / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    for index, record in enumerate(tqdm(records, desc="tile bank", disable=not progress)):
        part = parts / f"{index:06d}.npz"
        if part.is_file():
            continue
        values, sources = _shape_tiles(record, config, index)
        _atomic_save_npz(part, values=values, sources=sources)

    chunks = [np.load(parts / f"{i:06d}.npz") for i in range(len(records))]
    total = sum(len(c["sources"]) for c in chunks)
    p = config.tile_size
    values_tmp = directory / ".values.tmp.npy"
    values = reserved_memmap(values_tmp, np.float16, (total, p, p, p))
    shape_ids = np.empty(total, np.int32)
    sources = np.empty(total, np.int8)
    min_abs = np.empty(total, np.float32)
    worst_near_surface = 0.0
    start = 0
    for i, chunk in enumerate(chunks):
        exact = chunk["values"]
        stop = start + len(exact)
        rounded = exact.astype(np.float16)
        values[start:stop] = rounded
        near = np.abs(exact) <= 1.0  # the band that the clamp keeps, with room to spare
        if near.any():
            worst_near_surface = max(worst_near_surface, float(np.abs(rounded[near] - exact[near]).max()))
        shape_ids[start:stop] = i
        sources[start:stop] = chunk["sources"]
        min_abs[start:stop] = np.abs(exact).reshape(len(exact), -1).min(axis=1)
        start = stop
    values.flush()
    del values
    os.replace(values_tmp, directory / "values.npy")
    _atomic_save_npz(directory / "index.npz", shape=shape_ids, source=sources, min_abs=min_abs)
    manifest = {
        **settings,
        "shapes": [str(r.id) for r in records],
        "tiles": int(total),
        "float16_max_error_near_surface": worst_near_surface,
    }
    tmp = directory / ".manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, directory / "manifest.json")  # written last: its presence marks a complete bank
    shutil.rmtree(parts)
    return open_tile_bank(directory)


def open_tile_bank(directory: str | os.PathLike) -> TileBank:
    """Reopen a complete bank (values memory-mapped)."""
    directory = Path(directory)
    if not (directory / "manifest.json").is_file():
        raise DatasetError(f"{directory} holds no complete tile bank; build it with build_tile_bank")
    index = np.load(directory / "index.npz")
    return TileBank(
        values=np.load(directory / "values.npy", mmap_mode="r"),
        shape=index["shape"],
        source=index["source"],
        min_abs=index["min_abs"],
        directory=directory,
    )


def bank_manifest(bank: TileBank) -> dict:
    """The manifest a bank was built with (settings, shape ids, measured float16 error)."""
    return json.loads((bank.directory / "manifest.json").read_text())
