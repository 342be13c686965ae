"""Tile masks: evaluation task counts, training strategies, the paper's mixture, the known-empty rule."""

import numpy as np
import pytest

from poclab.errors import MaskError
from poclab.geometry.tiles import grid_to_tiles, tile_coords
from poclab.models.masks import (
    STRATEGIES,
    STRATEGY_PROBABILITIES,
    TASKS,
    apply_known_empty,
    sample_training_mask,
    sample_training_masks,
    strategy_mask,
    surface_tiles,
    task_mask,
)

COORDS = tile_coords(4)  # [64, 3]
UPPER = COORDS >= 2


def classify(mask):
    """Name the pattern of a 4x4x4 mask: ('octant', halves), ('half', axis, side), ('slice', axis, layer) or None."""
    given = ~mask
    if given.sum() == 8:
        for halves in np.ndindex(2, 2, 2):
            if np.array_equal(given, np.all(UPPER == np.array(halves, bool), axis=1)):
                return ("octant", halves)
    if mask.sum() == 32:
        for axis in range(3):
            for side in (0, 1):
                if np.array_equal(mask, UPPER[:, axis] == bool(side)):
                    return ("half", axis, side)
    if given.sum() == 16:
        for axis in range(3):
            for layer in range(4):
                if np.array_equal(given, COORDS[:, axis] == layer):
                    return ("slice", axis, layer)
    return None


def test_task_counts_and_regions():
    assert TASKS == ("Half", "Oct", "R25", "R50", "R75")
    half = task_mask("Half")
    assert half.shape == (64,) and half.dtype == bool
    np.testing.assert_array_equal(~half, COORDS[:, 1] < 2)  # the bottom half (low y) is given
    oct_ = task_mask("Oct")
    np.testing.assert_array_equal(~oct_, (COORDS[:, 0] >= 2) & (COORDS[:, 1] < 2) & (COORDS[:, 2] >= 2))
    for name, given in (("R25", 16), ("R50", 32), ("R75", 48)):
        assert (~task_mask(name, 4, seed=3)).sum() == given
    assert (~task_mask("Half", 2)).sum() == 4 and (~task_mask("Oct", 6)).sum() == 27


def test_task_seeds_and_names():
    np.testing.assert_array_equal(task_mask("R50", seed=1), task_mask("r50", seed=1))
    assert not np.array_equal(task_mask("R50", seed=1), task_mask("R50", seed=2))
    np.testing.assert_array_equal(task_mask("half", seed=1), task_mask("Half", seed=9))  # region tasks ignore seed
    with pytest.raises(MaskError, match="Half, Oct, R25"):
        task_mask("quarter")
    with pytest.raises(MaskError, match="even"):
        task_mask("Half", 3)


def test_each_strategy_gives_its_pattern_and_covers_every_choice():
    rng = np.random.default_rng(0)
    seen = {"octant": set(), "half": set(), "slice": set()}
    for _ in range(300):
        for name in seen:
            label = classify(strategy_mask(name, 4, rng))
            assert label is not None and label[0] == name
            seen[name].add(label[1:])
    assert len(seen["octant"]) == 8 and len(seen["half"]) == 6 and len(seen["slice"]) == 12


def test_strategy_masks_are_complements():
    rng = np.random.default_rng(2)
    halves = {classify(m)[1:]: m for m in (strategy_mask("half", 4, rng) for _ in range(200))}
    for axis in range(3):
        np.testing.assert_array_equal(halves[(axis, 0)], ~halves[(axis, 1)])  # the two sides split the grid
    octants = {classify(m)[1]: m for m in (strategy_mask("octant", 4, rng) for _ in range(200))}
    np.testing.assert_array_equal(sum((~m).astype(int) for m in octants.values()), 1)  # kept octants partition it
    slices = {classify(m)[1:]: m for m in (strategy_mask("slice", 4, rng) for _ in range(300))}
    for axis in range(3):
        np.testing.assert_array_equal(sum((~slices[(axis, k)]).astype(int) for k in range(4)), 1)


def test_explicit_choices_give_that_pattern():
    rng = np.random.default_rng(4)
    for axis in range(3):
        for side in (0, 1):
            mask = strategy_mask("half", 4, rng, axis=axis, side=side)
            assert classify(mask) == ("half", axis, side)
            np.testing.assert_array_equal(mask, (COORDS[:, axis] >= 2) == bool(side))  # side 1 masks the high half
        for layer in range(4):
            assert classify(strategy_mask("slice", 4, rng, axis=axis, layer=layer)) == ("slice", axis, layer)
    for octant in range(8):
        halves = ((octant >> 2) & 1, (octant >> 1) & 1, octant & 1)
        assert classify(strategy_mask("octant", 4, rng, octant=octant)) == ("octant", halves)
    np.testing.assert_array_equal(~strategy_mask("slice", 6, rng, axis=1, layer=5), tile_coords(6)[:, 1] == 5)


def reference_draws(strategy, seed):
    """What the strategy draws from the seed alone: (axis, side), (axis, layer) or the octant's halves."""
    rng = np.random.default_rng(seed)
    if strategy == "octant":
        return tuple(int(h) for h in rng.integers(0, 2, size=3))
    first, second = rng.integers(0, 3), rng.integers(0, 2 if strategy == "half" else 4)
    return int(first), int(second)


def test_unset_choices_keep_the_seeds_draws():
    for seed in range(30):
        for name in ("octant", "half", "slice"):
            drawn = classify(strategy_mask(name, 4, np.random.default_rng(seed)))[1:]
            expected = reference_draws(name, seed)
            assert drawn == ((expected,) if name == "octant" else expected)
        axis, side = reference_draws("half", seed)
        # Fixing one choice leaves the other as the seed drew it, and the generator where it would be.
        rng = np.random.default_rng(seed)
        assert classify(strategy_mask("half", 4, rng, axis=(axis + 1) % 3)) == ("half", (axis + 1) % 3, side)
        untouched = np.random.default_rng(seed)
        strategy_mask("half", 4, untouched)
        assert rng.random() == untouched.random()
        axis, layer = reference_draws("slice", seed)
        assert classify(strategy_mask("slice", 4, np.random.default_rng(seed), layer=3)) == ("slice", axis, 3)


def test_bad_explicit_choices():
    rng = np.random.default_rng(0)
    with pytest.raises(MaskError, match="takes no layer"):
        strategy_mask("half", 4, rng, layer=1)
    with pytest.raises(MaskError, match="takes no axis, octant"):
        strategy_mask("random", 4, rng, axis=0, octant=2)
    for bad in ({"axis": 3}, {"axis": -1}, {"side": 2}, {"axis": 1.0}, {"side": True}):
        with pytest.raises(MaskError, match="must be an integer"):
            strategy_mask("half", 4, rng, **bad)
    with pytest.raises(MaskError, match=r"layer must be an integer in 0\.\.3"):
        strategy_mask("slice", 4, rng, layer=4)
    with pytest.raises(MaskError, match=r"octant must be an integer in 0\.\.7"):
        strategy_mask("octant", 4, rng, octant=8)


def test_random_strategy_ratio():
    rng = np.random.default_rng(1)
    masks = np.stack([strategy_mask("random", 4, rng, ratio=0.4) for _ in range(2000)])
    assert abs(masks.mean() - 0.4) < 0.01
    assert abs(np.stack([strategy_mask("random", 4, rng, ratio=0.6) for _ in range(500)]).mean() - 0.6) < 0.02
    with pytest.raises(MaskError, match="random, octant, half, slice"):
        strategy_mask("stripes", 4, rng)


def test_mixture_frequencies_and_determinism():
    assert STRATEGIES == ("random", "octant", "half", "slice")
    assert abs(sum(STRATEGY_PROBABILITIES) - 1.0) < 1e-12
    masks = sample_training_masks(4000, 4, np.random.default_rng(5))
    assert masks.shape == (4000, 64) and masks.dtype == bool
    labels = [classify(m) for m in masks]
    counts = {name: sum(1 for lab in labels if lab is not None and lab[0] == name) for name in STRATEGIES[1:]}
    counts["random"] = sum(1 for lab in labels if lab is None)
    for name, p in zip(STRATEGIES, STRATEGY_PROBABILITIES):
        assert abs(counts[name] / 4000 - p) < 0.025, (name, counts)
    a = [sample_training_mask(4, np.random.default_rng(7)) for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])
    np.testing.assert_array_equal(masks, sample_training_masks(4000, 4, np.random.default_rng(5)))


def sphere_tiles(radius=0.6, n=16, p=4):
    c = -1 + (2 * np.arange(n) + 1) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    return grid_to_tiles(np.sqrt(x**2 + y**2 + z**2) - radius, p)  # [64, p, p, p]


def test_surface_tiles_matches_reference():
    tiles = sphere_tiles()
    reference = np.array([bool((t < 0).any() and (t > 0).any()) for t in tiles])
    got = surface_tiles(tiles)
    np.testing.assert_array_equal(got, reference)
    assert 0 < got.sum() < 64
    np.testing.assert_array_equal(surface_tiles(tiles < 0), reference)  # occupancy gives the same answer


def test_apply_known_empty():
    tiles = sphere_tiles()
    empty = ~surface_tiles(tiles)
    half = task_mask("Half")
    np.testing.assert_array_equal(apply_known_empty(half, tiles), half)  # region tasks: already all given
    shows_surface = ~surface_tiles(tiles)  # a mask built from what the input shows: surface tiles are given
    region = ~half
    out = apply_known_empty(shows_surface, tiles, region)
    np.testing.assert_array_equal(out[region], False)  # every observed tile is given, empty ones included
    np.testing.assert_array_equal(out[~region], shows_surface[~region])  # the unobserved part is not read
    assert (out != shows_surface).sum() == (empty & region).sum() > 0
    with pytest.raises(MaskError, match="same tiles"):
        apply_known_empty(half[:8], tiles)
