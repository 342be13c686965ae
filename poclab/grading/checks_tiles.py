"""Checkers of notebook ex01, part 1: cell centres, tiling and tile units (``docs/conventions.md``).

Each ``check_NAME`` runs the student's functions on small grids whose values name their own position
(``np.arange``), so that any misplaced sample shows, and compares with :mod:`poclab.geometry.grid`,
:mod:`poclab.geometry.tiles` and :mod:`poclab.geometry.tile_sampling`.
"""

from __future__ import annotations

import numpy as np

from poclab.geometry.grid import cell_centers
from poclab.geometry.tile_sampling import normalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles, tiles_to_grid
from poclab.grading.result import diagnose, fail, need_callable, need_shape, to_numpy

CENTRE_RULE = "x_i = -1 + (2i + 1)/N"
# (N, p): T = 2, 3 and 4 tiles per axis; T = 3 is odd, so a transposed tile order cannot pass by symmetry.
TILINGS = ((8, 4), (12, 4), (8, 2))


def check_cell_centres(cell_centres) -> None:
    """``cell_centres(n)`` -> (n,) float: the sample positions along one axis of the N^3 grid, in cube units."""
    need_callable(cell_centres, "cell_centres")
    for n in (4, 7, 16):
        got = to_numpy(cell_centres(n), f"cell_centres({n})")
        need_shape(got, (n,), f"cell_centres({n})", "one position per sample along the axis")
        i = np.arange(n)
        diagnose(got, cell_centers(n), [
            (np.linspace(-1.0, 1.0, n), "your samples include the cube's faces -1 and 1 (np.linspace(-1, 1, N)); "
                                        f"poclab samples the cell centres, {CENTRE_RULE}, so none lies on a face"),
            (-1.0 + 2.0 * i / n, "your positions are the cells' lower corners, half a voxel (1/N) too low: "
                                 f"{CENTRE_RULE}"),
            (-1.0 + 2.0 * (i + 1) / n, "your positions are the cells' upper corners, half a voxel (1/N) too high: "
                                       f"{CENTRE_RULE}"),
            ((i + 0.5) / n, f"your centres are those of [0, 1]; the cube is [-1, 1]: {CENTRE_RULE}"),
            (-1.0 + (2.0 * i + 1.0) / (2 * n), "you divided by 2N; the cube is 2 wide, so a voxel is 2/N and "
                                               f"{CENTRE_RULE}"),
        ], f"cell_centres({n})")


def _column_major(tiles: np.ndarray, t: int) -> np.ndarray:
    """The same tiles in the other token order, t = (k * T + j) * T + i (x fastest)."""
    return tiles.reshape(t, t, t, *tiles.shape[1:]).transpose(2, 1, 0, 3, 4, 5).reshape(tiles.shape)


def check_tile_untile(tile_grid, untile_grid) -> None:
    """``tile_grid(grid, p)``: [N, N, N] -> [T^3, p, p, p] in token order; ``untile_grid(tiles)`` its inverse."""
    need_callable(tile_grid, "tile_grid")
    need_callable(untile_grid, "untile_grid")
    for n, p in TILINGS:
        t = n // p
        grid = np.arange(n**3, dtype=np.float64).reshape(n, n, n)  # each value says where it sits
        expected = grid_to_tiles(grid, p)
        got = to_numpy(tile_grid(grid.copy(), p), f"tile_grid(grid of {n}^3, {p})")
        need_shape(got, expected.shape, f"tile_grid(grid of {n}^3, {p})",
                   f"T^3 = {t ** 3} tiles of {p}^3 samples, [T^3, p, p, p]")
        if not np.array_equal(got, expected):
            if np.array_equal(got, grid.reshape(expected.shape)):
                fail("you reshaped the grid without moving its axes, so a 'tile' is a run of samples along z, not a "
                     "p x p x p block: reshape to [T, p, T, p, T, p], move the axes to [T, T, T, p, p, p], reshape")
            if np.array_equal(got, _column_major(expected, t)):
                fail("your tiles are right but in the wrong token order: tokens are row-major over the tile "
                     "coordinates (i, j, k), t = (i*T + j)*T + k, so z (k) runs fastest")
            if np.array_equal(got, expected.transpose(0, 3, 2, 1)):
                fail("your tiles hold the right samples with their axes reversed ([z, y, x]); index each tile "
                     "[x, y, z] like the grid")
            if np.array_equal(np.sort(got.reshape(len(got), -1), axis=1), np.sort(expected.reshape(len(got), -1),
                                                                                     axis=1)):
                fail("every tile holds the right samples but in a scrambled order inside the tile; keep [x, y, z]")
            fail(f"tile_grid(grid of {n}^3, {p}) does not match poclab.geometry.tiles.grid_to_tiles: tile 1 should "
                 f"hold the block x 0..{p - 1}, y 0..{p - 1}, z {p}..{2 * p - 1}")
        back = to_numpy(untile_grid(expected.copy()), f"untile_grid(tiles of {p}^3)")
        need_shape(back, grid.shape, f"untile_grid({t ** 3} tiles of {p}^3)", f"a grid of {n}^3 samples")
        if not np.array_equal(back, tiles_to_grid(expected)):
            if np.array_equal(back, expected.reshape(grid.shape)):
                fail("untile_grid reshapes the tiles without moving their axes back: reshape to "
                     "[T, T, T, p, p, p], move the axes to [T, p, T, p, T, p], then reshape to [N, N, N]")
            if np.array_equal(back, tiles_to_grid(_column_major(expected, t))):
                fail("untile_grid reads the tiles in the wrong token order: token t = (i*T + j)*T + k is tile "
                     "(i, j, k), z fastest")
            fail("untile_grid(tile_grid(grid)) does not give the grid back; it must undo tile_grid exactly")


def check_tile_units(to_tile_units) -> None:
    """``to_tile_units(tiles, resolution)``: tiles [T^3, p, p, p] in cube units -> divided by the tile side 2p/N."""
    need_callable(to_tile_units, "to_tile_units")
    rng = np.random.default_rng(3)
    for n, p in ((16, 4), (12, 4), (64, 16)):
        tiles = rng.normal(0.0, 0.3, size=((n // p) ** 3, p, p, p))
        got = to_numpy(to_tile_units(tiles.copy(), n), f"to_tile_units(tiles of {p}^3, {n})")
        need_shape(got, tiles.shape, f"to_tile_units(tiles of {p}^3, {n})", "the tiles keep their shape")
        side = 2.0 * p / n
        diagnose(got, normalize_grid_tiles(tiles, n), [
            (tiles / (2.0 / n), "you divided by the voxel size 2/N; divide by the tile's side 2p/N (then one voxel "
                                "is 1/p in tile units)"),
            (tiles * side, "you multiplied by the tile side 2p/N; divide by it"),
            (tiles / p, "you divided by p; divide by the tile's side in cube units, 2p/N"),
            (tiles / (p / n), "you divided by p/N, half the tile's side: the cube [-1, 1] is 2 wide, so a tile "
                              "is 2p/N"),
        ], f"to_tile_units(tiles of {p}^3, {n})")
