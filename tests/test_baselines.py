"""Baselines: input only, and retrieval against a brute-force nearest search."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from completion_helpers import keep_given_tiles, save_small_models, small_completer, sphere_grid
from poclab.data.dataset import ShapeRecord
from poclab.errors import DatasetError
from poclab.models.masks import task_mask
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.evaluate.baselines import input_only, retrieval
from poclab.complete.completer import Completer
from poclab.models.grid_codes import encode_grid
from poclab.complete.shape_input import partial_sdf


def test_input_only_is_the_partial_sdf():
    sdf = sphere_grid(32, 0.5)
    mask = task_mask("Oct", 4)
    base = input_only(sdf, mask, 8)
    assert np.array_equal(base.sdf, partial_sdf(sdf, mask, 8)) and base.retrieved_id is None
    assert len(base.mesh.faces) > 0 and np.all(base.mesh.vertices.min(axis=0) >= -0.6)
    assert len(input_only(sdf, np.ones(64, bool), 8).mesh.faces) == 0  # nothing given, nothing there


def test_nearest_matches_brute_force():
    rng = np.random.default_rng(0)
    index = RetrievalIndex(rng.normal(size=(7, 64, 5)).astype(np.float32), tuple("abcdefg"))
    for seed in range(5):
        query = rng.normal(size=(64, 5)).astype(np.float32)
        mask = task_mask("R25", 4, seed)
        brute = min(range(7), key=lambda s: sum(
            float(np.sum((index.tokens[s, t] - query[t]) ** 2)) for t in range(64) if not mask[t]))
        assert index.nearest(query, mask) == brute
        pasted, j = index.paste(query, mask)
        assert j == brute and np.array_equal(pasted[~mask], query[~mask])
        assert np.array_equal(pasted[mask], index.tokens[j][mask])


def test_no_given_tile_retrieves_the_first_shape_and_empty_index_fails():
    index = RetrievalIndex(np.random.default_rng(1).normal(size=(3, 64, 2)).astype(np.float32), ("x", "y", "z"))
    assert index.nearest(np.zeros((64, 2), np.float32), np.ones(64, bool)) == 0
    with pytest.raises(DatasetError):
        RetrievalIndex(np.zeros((0, 64, 2), np.float32), ())
    single = RetrievalIndex(np.zeros((1, 64, 2), np.float32), ("only",))
    with pytest.raises(DatasetError, match="no shape other"):
        single.nearest(np.zeros((64, 2), np.float32), np.zeros(64, bool), exclude_id="only")


def test_retrieving_the_query_itself_is_the_reconstruction():
    completer = small_completer()
    shapes = [(f"s{i}", sphere_grid(32, r, (0.1 * i, 0.0, 0.0))) for i, r in enumerate((0.3, 0.5, 0.7))]
    index = RetrievalIndex.from_grids(completer, shapes, progress=False)
    sdf, mask = shapes[1][1], task_mask("Half", 4)
    result = retrieval(completer, index, sdf, mask)
    assert result.retrieved_id == "s1"
    # the given tiles keep the input's SDF (keep_given "sdf"), the unknown ones are the query's own reconstruction
    expected = keep_given_tiles(completer.reconstruct(sdf), sdf, mask, completer.config.tile_size)
    np.testing.assert_allclose(result.sdf, expected, atol=1e-6)
    completer.keep_given = "latents"
    np.testing.assert_allclose(retrieval(completer, index, sdf, mask).sdf, completer.reconstruct(sdf), atol=1e-6)
    assert retrieval(completer, index, sdf, mask, exclude_id="s1").retrieved_id in {"s0", "s2"}


def test_index_from_latent_cache_equals_encoding(tmp_path):
    completer = Completer.from_checkpoints(*save_small_models(tmp_path))
    records = [ShapeRecord(id=f"s{i}", category="ball", split="train", sdf=sphere_grid(32, 0.3 + 0.2 * i),
                           vertices=np.zeros((0, 3), np.float32), faces=np.zeros((0, 3), np.int32))
               for i in range(2)]
    index = RetrievalIndex.from_latent_cache(completer, records, tmp_path / "cache", progress=False)
    assert index.shape_ids == ("s0", "s1")
    with torch.no_grad():
        expected = np.stack([encode_grid(completer.pvae, r.sdf, completer.config.resolution).numpy() for r in records])
    np.testing.assert_allclose(index.tokens, expected, atol=1e-6)
    np.testing.assert_allclose(index.tokens[1], completer.encode_grid(records[1].sdf).numpy(), atol=1e-6)
