"""The ground-truth tiles of every training shape, cached on disk once for the decoded-SDF term of SLT training.

The term (:mod:`poclab.models.surface_loss`) compares decoded predictions with each batch's ground-truth tiles.
Loading and tiling a batch's shape files anew at every step is a sizeable share of a training step on a CPU, and the
same files come back every epoch; reading the batch's rows of one array is far cheaper (both are measured in
``docs/performance.md``). ``<cache>/truth-<key>.npy`` holds all of them as one (S, T, p, p, p) float32 array:
S shapes in the order given, T tiles in row-major tile order, tile-normalized
(:func:`poclab.geometry.tile_sampling.normalized_grid_tiles`, the very values the direct path computes, so a run
with the cache and one without it train the same, bit for bit). It is opened memory-mapped: a step reads its
batch's rows, and the operating system keeps what fits in its page cache.

Size: S * N^3 * 4 bytes, 1 MiB per shape at 64^3. ``key`` hashes the data set's contents and the tiling, so new
data gives a new cache instead of a stale one. The file is written whole and then renamed into place; an interrupted
build starts over, which costs little: one pass over shape files that the data set's fingerprint has just read.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from poclab.errors import DatasetError
from poclab.geometry.tile_sampling import normalized_grid_tiles
from poclab.mapped_cache import reserved_memmap
from poclab.train.cache_keys import cache_key, dataset_fingerprint


def truth_tile_cache_path(cache_dir: str | os.PathLike, data_fingerprint: str, tile_size: int,
                          resolution: int) -> Path:
    """Where the cache of these shapes and this tiling lives (it may not exist yet)."""
    identity = {"data": data_fingerprint, "tile_size": tile_size, "resolution": resolution}
    return Path(cache_dir) / f"truth-{cache_key(identity)}.npy"


def build_truth_tile_cache(
    records: Sequence,
    tile_size: int,
    resolution: int,
    cache_dir: str | os.PathLike,
    progress: bool = True,
    data_fingerprint: str | None = None,
) -> np.ndarray:
    """(S, T, p, p, p) float32 tile-normalized ground truth of ``records``, read-only and memory-mapped.

    Built on the first call (one pass over the shape files), opened on later ones. ``data_fingerprint`` is
    ``dataset_fingerprint(records)`` when the caller has it already (it hashes every shape's arrays).

    Raises:
        DatasetError: ``records`` is empty, or a shape's grid is not ``resolution`` cubed.
        OSError: the cache folder has no room for the cache (:func:`~poclab.mapped_cache.reserved_memmap`).
    """
    if len(records) == 0:
        raise DatasetError("no shapes to tile: the split is empty; pass a data set whose split holds shapes (--data)")
    final = truth_tile_cache_path(cache_dir, data_fingerprint or dataset_fingerprint(records), tile_size, resolution)
    if not final.is_file():
        final.parent.mkdir(parents=True, exist_ok=True)
        tiles_per_axis = resolution // tile_size
        shape = (len(records), tiles_per_axis**3, tile_size, tile_size, tile_size)
        tmp = final.with_name(f".{final.name}.tmp.npy")
        try:
            out = reserved_memmap(tmp, np.float32, shape)
            for i in tqdm(range(len(records)), desc="tile shapes", unit="shape", disable=not progress):
                sdf = records[i].sdf
                if sdf.shape != (resolution,) * 3:
                    raise DatasetError(f"shape {i} has a {sdf.shape} grid, not {resolution}^3; use a data set "
                                       f"built at the model's resolution (-r {resolution})")
                out[i] = normalized_grid_tiles(sdf, tile_size, resolution)
            out.flush()
            del out
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return np.load(final, mmap_mode="r")
