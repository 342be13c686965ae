"""Tiles: exact round trips, token order, coordinates, and the surface-tile sampler against analytic spheres."""

import numpy as np
import pytest
import torch
import trimesh

from poclab.errors import MaskError, ResolutionError
from poclab.geometry.grid import cell_centers, grid_points
from poclab.geometry.tile_sampling import (
    denormalize_grid_tiles,
    normalize_grid_tiles,
    sample_surface_tiles,
    tile_offsets,
)
from poclab.geometry.tiles import grid_to_tiles, point_tiles, replace_tiles, tile_bounds, tile_coords, tiles_to_grid


def naive_tiles(grid, p):
    """Slow obvious reference: loop over tile coordinates in row-major (i, j, k) order."""
    t = grid.shape[0] // p
    out = []
    for i in range(t):
        for j in range(t):
            for k in range(t):
                out.append(grid[i * p : (i + 1) * p, j * p : (j + 1) * p, k * p : (k + 1) * p])
    return np.stack(out)


def test_replace_tiles_matches_slice_by_slice_reference():
    rng = np.random.default_rng(3)
    n, p = 12, 4
    grid = rng.normal(size=(n, n, n))
    mask = rng.random(27) < 0.4
    blocks = rng.normal(size=(int(mask.sum()), p, p, p)).astype(np.float32)
    expected = grid.astype(np.float32).copy()
    expected_scalar = grid.astype(np.float32).copy()
    selected = iter(blocks)
    for token, (i, j, k) in enumerate(tile_coords(n // p)):
        if mask[token]:
            region = (slice(i * p, (i + 1) * p), slice(j * p, (j + 1) * p), slice(k * p, (k + 1) * p))
            expected[region] = next(selected)
            expected_scalar[region] = 7.0
    out = replace_tiles(grid, mask, blocks, p)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(replace_tiles(grid, mask, 7.0, p), expected_scalar)
    np.testing.assert_array_equal(replace_tiles(grid, np.zeros(27, bool), 7.0, p), grid.astype(np.float32))
    assert not np.shares_memory(out, grid)
    with pytest.raises(MaskError, match="26 entries but the grid has 27 tiles"):
        replace_tiles(grid, mask[:-1], 7.0, p)


@pytest.mark.parametrize("n,p", [(8, 2), (12, 4), (16, 16), (24, 8), (64, 16)])
def test_tiles_match_naive_reference_and_round_trip(n, p):
    grid = np.random.default_rng(0).normal(size=(n, n, n)).astype(np.float32)
    tiles = grid_to_tiles(grid, p)
    assert tiles.shape == ((n // p) ** 3, p, p, p)
    np.testing.assert_array_equal(tiles, naive_tiles(grid, p))
    np.testing.assert_array_equal(tiles_to_grid(tiles), grid)


def test_tiles_work_on_batched_torch_tensors():
    grid = torch.randn(2, 3, 16, 16, 16)
    tiles = grid_to_tiles(grid, 4)
    assert tiles.shape == (2, 3, 64, 4, 4, 4)
    np.testing.assert_array_equal(tiles[1, 2].numpy(), naive_tiles(grid[1, 2].numpy(), 4))
    assert torch.equal(tiles_to_grid(tiles), grid)


def test_token_order_and_coordinates_agree():
    coords = tile_coords(4)
    assert coords.shape == (64, 3)
    t = np.arange(64)
    np.testing.assert_array_equal(coords[:, 0] * 16 + coords[:, 1] * 4 + coords[:, 2], t)
    # Tile bounds contain exactly the cell centres the tile holds.
    n, p = 32, 8
    centres = grid_points(n).reshape(n, n, n, 3)
    tiles = grid_to_tiles(np.moveaxis(centres, -1, 0), p)  # (3, T, p, p, p)
    bounds = tile_bounds(n // p)
    for tok in (0, 5, 63):
        pts = tiles[:, tok].reshape(3, -1).T
        assert np.all(pts > bounds[tok, 0]) and np.all(pts < bounds[tok, 1])


def test_point_tiles_agree_with_the_tile_cut_of_the_grid():
    n, p = 16, 4
    centres = grid_points(n).reshape(n, n, n, 3)
    # every cell of a tile holds that tile's token; point_tiles of the cell centres must read the same
    token_grid = tiles_to_grid(np.broadcast_to(np.arange(64)[:, None, None, None], (64, p, p, p)).copy())
    np.testing.assert_array_equal(point_tiles(centres.reshape(-1, 3), n // p), token_grid.reshape(-1))
    # shared faces go up, the cube's own faces and points beyond them to the nearest tile
    assert point_tiles(np.array([[-0.5, 0.0, 0.5]]), 4).tolist() == [(1 * 4 + 2) * 4 + 3]
    assert point_tiles(np.array([[-1.0, 1.0, 3.0], [-7.0, -1.0, 1.0]]), 4).tolist() == [15, 3]


@pytest.mark.parametrize("n", [0, -16, 20, 15.5])
def test_bad_sizes_raise_resolution_error(n):
    with pytest.raises(ResolutionError):
        if n == 20:
            grid_to_tiles(np.zeros((20, 20, 20)), 16)
        else:
            cell_centers(n)
    with pytest.raises(ResolutionError):
        tiles_to_grid(np.zeros((10, 4, 4, 4)))


def test_cell_centres_are_symmetric_and_partition_the_cube():
    c = cell_centers(8)
    np.testing.assert_allclose(c, -c[::-1])
    np.testing.assert_allclose(np.diff(c), 0.25)
    assert c[0] == pytest.approx(-1 + 1 / 8)


def test_surface_tiles_of_a_sphere_match_the_analytic_sdf():
    radius = 0.5
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    batch = sample_surface_tiles(sphere, count=12, tile_size=8, seed=3)
    assert batch.values.shape == (12, 8, 8, 8) and batch.values.dtype == np.float32
    assert np.all((batch.sides >= 0.1) & (batch.sides <= 1.0))
    pts = batch.centers[:, None, :] + tile_offsets(8)[None] * batch.sides[:, None, None]
    analytic = (np.linalg.norm(pts, axis=-1) - radius) / batch.sides[:, None]
    # The icosphere is inscribed in the sphere: its faces sit up to ~1e-3 inside at subdivision 5.
    np.testing.assert_allclose(batch.values.reshape(12, -1), analytic, atol=2e-3 / 0.1)
    # Tiles are near the surface: the centre lies within a few sides of it.
    dist = np.abs(np.linalg.norm(batch.centers, axis=1) - radius)
    assert np.all(dist < 3 * np.sqrt(3) * batch.sides / 3 + 1e-6)


def test_surface_tiles_are_seeded():
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    a = sample_surface_tiles(box, 5, 4, seed=7)
    b = sample_surface_tiles(box, 5, 4, seed=7)
    c = sample_surface_tiles(box, 5, 4, seed=8)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.array_equal(a.values, c.values)


def test_grid_tile_normalization_round_trips():
    tiles = np.random.default_rng(1).normal(size=(64, 16, 16, 16))
    np.testing.assert_allclose(normalize_grid_tiles(tiles, 64), tiles / 0.5)
    np.testing.assert_allclose(denormalize_grid_tiles(normalize_grid_tiles(tiles, 64), 64), tiles)
