"""The ground-truth tile cache of the decoded-SDF term: the same values as tiling each grid directly, built once,
keyed by the data, and never left half-written."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from poclab.errors import DatasetError
from poclab.geometry.tile_sampling import normalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles
from poclab.train.cache_keys import cache_key, dataset_fingerprint
from poclab.train.truth_tile_cache import build_truth_tile_cache, truth_tile_cache_path
from test_train import RESOLUTION, records  # noqa: F401 (records is a fixture)

TILE = 8


def direct(record) -> np.ndarray:
    """The slow obvious reference: tile the grid, then normalize, in float32."""
    return normalize_grid_tiles(grid_to_tiles(record.sdf.astype(np.float32), TILE), RESOLUTION).astype(np.float32)


class Unreadable:
    """Records whose grids must not be read (a second call has to open the cache, not tile again)."""

    def __init__(self, records):
        self.records = records

    def __len__(self):
        return len(self.records)

    def __getitem__(self, i):
        raise AssertionError("the cache was rebuilt")


def test_cache_holds_the_directly_tiled_grids_and_is_opened_read_only(records, tmp_path):  # noqa: F811
    tiles = build_truth_tile_cache(records, TILE, RESOLUTION, tmp_path, progress=False)
    assert tiles.shape == (len(records), (RESOLUTION // TILE) ** 3, TILE, TILE, TILE) and tiles.dtype == np.float32
    for i, record in enumerate(records):
        assert np.array_equal(tiles[i], direct(record))  # bit for bit: runs with the cache train as runs without
    assert not tiles.flags.writeable
    with pytest.raises(ValueError):
        tiles[0, 0, 0, 0, 0] = 1.0
    fingerprint = dataset_fingerprint(records)
    again = build_truth_tile_cache(Unreadable(records), TILE, RESOLUTION, tmp_path, progress=False,
                                   data_fingerprint=fingerprint)
    assert np.array_equal(again, tiles)
    assert [p.name for p in tmp_path.iterdir()] == [truth_tile_cache_path(tmp_path, fingerprint, TILE,
                                                                          RESOLUTION).name]


def test_other_data_or_tiling_gets_its_own_file(records, tmp_path):  # noqa: F811
    moved = [replace(records[0], sdf=records[0].sdf + 0.01), records[1]]
    a = truth_tile_cache_path(tmp_path, dataset_fingerprint(records), TILE, RESOLUTION)
    assert a != truth_tile_cache_path(tmp_path, dataset_fingerprint(moved), TILE, RESOLUTION)
    assert a != truth_tile_cache_path(tmp_path, dataset_fingerprint(records), 16, RESOLUTION)
    tiles = build_truth_tile_cache(moved, TILE, RESOLUTION, tmp_path, progress=False)
    assert np.array_equal(tiles[0], direct(moved[0]))


def test_bad_input_is_refused_and_an_interrupted_build_leaves_nothing(records, tmp_path):  # noqa: F811
    with pytest.raises(DatasetError, match="empty"):
        build_truth_tile_cache([], TILE, RESOLUTION, tmp_path, progress=False)
    with pytest.raises(DatasetError, match="-r 64"):
        build_truth_tile_cache(records, TILE, 64, tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []  # the half-written file is gone, no final file appeared


def test_cache_names_stay_those_of_earlier_releases(tmp_path):
    # The values are the names the earlier, inline hashing gave; a change would silently rebuild every cache on
    # disk (the latent cache hashes its keys in insertion order, the others sorted).
    assert truth_tile_cache_path(tmp_path, "b", 16, 64).name == "truth-9d954c1c416b13a3.npy"
    latent_identity = {"pvae": "a", "data": "b", "refine": {"steps": 10, "lr": 0.05}}
    assert cache_key(latent_identity, sort_keys=False) == "c28c8102f136d33f"
    assert cache_key(latent_identity) != cache_key(latent_identity, sort_keys=False)
