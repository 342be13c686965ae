"""The CD-by-tile figure draws each tile's share in its own layer, row and column."""

from __future__ import annotations

import numpy as np
import pytest

from poclab.errors import PoclabError
from poclab.geometry.tiles import tile_coords
from poclab.widgets.plots.tile_shares import plot_cd_by_tile, tile_layers


def test_layers_put_tile_i_j_k_at_panel_j_row_k_column_i():
    coords = tile_coords(4)
    shares = 100.0 * coords[:, 0] + 10.0 * coords[:, 1] + coords[:, 2]  # the share names its tile
    layers = tile_layers(shares)
    for i, j, k in coords:
        assert layers[j, k, i] == 100 * i + 10 * j + k


def test_figure_shows_both_directions_per_layer_and_marks_given_tiles():
    rng = np.random.default_rng(0)
    to_truth, to_completion = rng.random(64), rng.random(64)
    to_completion[5] = np.inf  # drawn at the top of the scale, not dropped
    mask = np.ones(64, bool)
    mask[[0, 21]] = False  # tiles (0, 0, 0) and (1, 1, 1) are given
    fig = plot_cd_by_tile(to_truth, to_completion, mask, title="x")
    panels = [ax for ax in fig.axes if ax.images]
    assert len(panels) == 8
    np.testing.assert_allclose(panels[1].images[0].get_array(), tile_layers(to_truth)[1])  # row 0, layer j=1
    np.testing.assert_allclose(panels[4].images[0].get_array(), tile_layers(to_completion)[0])  # row 1, j=0
    top = max(to_truth.max(), to_completion[np.isfinite(to_completion)].max())  # the shared colour scale's top
    assert panels[5].images[0].get_array()[1, 0] == pytest.approx(top)  # tile 5 = (0, 1, 1): row 1, layer j=1
    dots = [tuple(map(tuple, c.get_offsets())) for ax in panels[:4] for c in ax.collections]
    assert dots[0] == ((0.0, 0.0),) and dots[1] == ((1.0, 1.0),)  # layer 0: (i, k) = (0, 0); layer 1: (1, 1)


def test_mismatched_or_non_cubic_shares_are_refused():
    with pytest.raises(PoclabError, match="cubic tile grid"):
        tile_layers(np.zeros(10))
    with pytest.raises(PoclabError, match="one per tile for both"):
        plot_cd_by_tile(np.zeros(64), np.zeros(8))
