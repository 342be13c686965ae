"""Each tile's share of the Chamfer distance: sums to compute_metrics' CD, follows analytic shapes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import sphere_at
from poclab.errors import MeshError
from poclab.geometry.chamfer_by_tile import chamfer_by_tile
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.tiles import point_tiles

CONFIG = MetricConfig(points=20_000, seed=3)


def test_shares_sum_to_the_cd_of_compute_metrics():
    pred, truth = sphere_at(0.5, (0.05, -0.1, 0.0)), sphere_at(0.45)
    to_truth, to_pred = chamfer_by_tile(pred, truth, 4, CONFIG)
    assert to_truth.shape == to_pred.shape == (64,) and (to_truth >= 0).all() and (to_pred >= 0).all()
    assert to_truth.sum() + to_pred.sum() == pytest.approx(compute_metrics(pred, truth, config=CONFIG)["cd"], rel=1e-9)


def test_concentric_spheres_share_equally_among_octants_and_match_the_analytic_cd():
    r_pred, r_truth = 0.5, 0.4
    to_truth, to_pred = chamfer_by_tile(sphere_at(r_pred), sphere_at(r_truth), 2, CONFIG)
    # every nearest distance is the gap between the radii (up to the facets), at the scale of the truth's diagonal
    diagonal = 2 * r_truth * np.sqrt(3)
    expected = 1000 * ((r_pred - r_truth) / diagonal) ** 2
    assert to_truth.sum() == pytest.approx(expected, rel=0.02) and to_pred.sum() == pytest.approx(expected, rel=0.02)
    for shares in (to_truth, to_pred):  # the 8 octants of a sphere about the centre are alike
        np.testing.assert_allclose(shares, shares.sum() / 8, rtol=0.1)


def test_a_spurious_part_shows_in_its_own_tile_and_one_direction():
    truth = sphere_at(0.4)
    blob = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    blob.apply_translation((0.75, 0.75, 0.75))
    to_truth, to_pred = chamfer_by_tile(trimesh.util.concatenate([truth, blob]), truth, 4, CONFIG)
    corner = point_tiles(np.array([[0.75, 0.75, 0.75]]), 4)[0]
    assert corner == 63 and to_truth.argmax() == corner and to_truth[corner] > 0.95 * to_truth.sum()
    assert to_pred.sum() < 0.01 * to_truth.sum()  # nothing of the truth is missing from the completion


def test_empty_completion_and_empty_truth():
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    to_truth, to_pred = chamfer_by_tile(empty, sphere_at(0.4), 4, CONFIG)
    assert (to_truth == 0).all() and np.isinf(to_pred).all()
    with pytest.raises(MeshError, match="ground-truth mesh has no surface"):
        chamfer_by_tile(sphere_at(0.4), empty, 4, CONFIG)
