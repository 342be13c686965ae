"""Checkers of notebook ex01, part 2: the evaluation masks and the known-empty rule (``docs/conventions.md``).

A mask is a bool array of T^3 entries in token order, **True = unknown** (masked), as in MAE. The checkers compare
with :func:`poclab.models.masks.task_mask` and :func:`poclab.models.masks.apply_known_empty`, and recognise the
usual wrong answers: the inverted polarity, a half or octant along the wrong axis, a random mask with the wrong
number of tiles.
"""

from __future__ import annotations

import numpy as np

from poclab.geometry.tiles import tile_coords
from poclab.grading.result import fail, need_callable, to_bool_mask
from poclab.models.masks import apply_known_empty, task_mask

AXES = "xyz"
POLARITY = "True means unknown (masked), False given"


def _halves(t: int) -> np.ndarray:
    return tile_coords(t) >= t // 2  # [T^3, 3]: True in the upper half of each axis


def check_half_mask(half_mask) -> None:
    """``half_mask(T)`` -> [T^3] bool, True = unknown: the Half task gives the bottom half (low y, j < T/2)."""
    need_callable(half_mask, "half_mask")
    for t in (4, 2, 6):
        got = to_bool_mask(half_mask(t), t**3, f"half_mask({t})")
        expected = task_mask("Half", t)
        if np.array_equal(got, expected):
            continue
        if np.array_equal(got, ~expected):
            fail(f"your mask is inverted: {POLARITY}; the Half task gives the bottom half (j < T/2), so the "
                 "top half is True")
        upper = _halves(t)
        for axis in (0, 2):
            for flipped in (False, True):
                if np.array_equal(got, upper[:, axis] ^ flipped):
                    fail(f"your half is cut along {AXES[axis]}; up is +y, so the Half task gives the low-y half "
                         f"(the second tile coordinate j < T/2)" + (", and the mask is inverted" if flipped else ""))
        fail(f"half_mask({t}) should be True for the {t ** 3 // 2} tiles with j >= T/2 (top) and False for the "
             f"bottom half; yours has {int(got.sum())} True")


def check_oct_mask(oct_mask) -> None:
    """``oct_mask(T)`` -> [T^3] bool: Oct gives one octant, high x, low y, high z (i >= T/2, j < T/2, k >= T/2)."""
    need_callable(oct_mask, "oct_mask")
    for t in (4, 2, 6):
        got = to_bool_mask(oct_mask(t), t**3, f"oct_mask({t})")
        expected = task_mask("Oct", t)
        if np.array_equal(got, expected):
            continue
        upper = _halves(t)
        for hx in (0, 1):
            for hy in (0, 1):
                for hz in (0, 1):
                    octant = np.all(upper == np.array([hx, hy, hz], dtype=bool), axis=1)
                    name = f"{'high' if hx else 'low'} x, {'high' if hy else 'low'} y, {'high' if hz else 'low'} z"
                    if np.array_equal(got, octant) and (hx, hy, hz) == (1, 0, 1):
                        fail(f"your mask is inverted: {POLARITY}; the given octant is False and the other seven "
                             "are True")
                    if np.array_equal(got, ~octant) or np.array_equal(got, octant):
                        inverted = ", and the mask is inverted" if np.array_equal(got, octant) else ""
                        fail(f"you gave the octant {name}; Oct gives high x, low y, high z "
                             f"(i >= T/2, j < T/2, k >= T/2){inverted}")
        fail(f"oct_mask({t}) should have {t ** 3 - t ** 3 // 8} True (unknown) and {t ** 3 // 8} False (the given "
             f"octant i >= T/2, j < T/2, k >= T/2); yours has {int(got.sum())} True")


def check_random_mask(random_mask) -> None:
    """``random_mask(fraction, T, rng)`` -> [T^3] bool: exactly round(fraction * T^3) tiles given (False),
    chosen at random from ``rng`` (a numpy Generator), every tile equally likely."""
    need_callable(random_mask, "random_mask")
    for fraction, t in ((0.25, 4), (0.45, 4), (0.75, 6)):
        n, k = t**3, round(fraction * t**3)
        masks = [to_bool_mask(random_mask(fraction, t, np.random.default_rng(seed)), n,
                              f"random_mask({fraction}, {t}, rng)") for seed in range(6)]
        given = [int((~m).sum()) for m in masks]
        if any(g != k for g in given):
            if all(n - g == k for g in given):
                fail(f"your mask hides {k} tiles and gives {n - k}: {POLARITY}, and fraction is the share of "
                     f"tiles given, so {k} entries must be False")
            if all(g == int(fraction * n) for g in given):
                fail(f"use round(fraction * T^3), not int(): {fraction} x {n} = {fraction * n:g} gives {k} tiles")
            counts = ", ".join(str(g) for g in sorted(set(given)))
            varies = ("; choose exactly that many tiles with rng.permutation (or rng.choice without replacement), "
                      "not a coin flip per tile") if len(set(given)) > 1 else ""
            fail(f"the number of given (False) tiles must be exactly round(fraction * T^3) = {k} for fraction "
                 f"{fraction} and T = {t}; yours gave {counts}{varies}")
        if all(np.array_equal(m, masks[0]) for m in masks):
            fail("your mask is the same for every generator: draw the tiles from the rng argument")
        again = to_bool_mask(random_mask(fraction, t, np.random.default_rng(0)), n, "random_mask")
        if not np.array_equal(again, masks[0]):
            fail("two generators with the same seed gave different masks: draw from the rng argument only "
                 "(not from np.random or a generator made inside your function)")
    ever_given = np.zeros(64, dtype=bool)
    for seed in range(60):
        ever_given |= ~to_bool_mask(random_mask(0.45, 4, np.random.default_rng(100 + seed)), 64, "random_mask")
    if not ever_given.all():
        fail(f"tile {int(np.flatnonzero(~ever_given)[0])} was never given in 60 draws: every tile must be "
             "equally likely to be given")


def _known_empty_case() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eight 3^3 tiles (a 2^3 tile grid), a mask and an observed region; each tile tests one part of the rule."""
    rng = np.random.default_rng(5)
    surface = rng.normal(0.0, 1.0, size=27)
    surface[0], surface[1] = -0.5, 0.5  # both signs: holds surface
    outside = rng.uniform(0.1, 1.0, size=27)
    inside = -rng.uniform(0.1, 1.0, size=27)
    touches_out = outside.copy()
    touches_out[4] = 0.0  # a sample exactly on the surface, the rest outside
    touches_in = inside.copy()
    touches_in[9] = 0.0
    #         tile:  0        1        2       3            4        5        6        7
    tiles = np.stack([surface, outside, inside, touches_out, outside, surface, outside, touches_in])
    mask = np.array([False, True, True, True, True, True, False, True])
    region = np.array([True, True, True, True, False, False, True, True])  # 4 and 5 lie outside what was seen
    return mask, tiles.reshape(8, 3, 3, 3), region


def check_known_empty(known_empty) -> None:
    """``known_empty(mask, tiles, region=None)`` -> [T] bool: the empty tiles of the observed region become given.

    mask [T] bool (True = unknown); tiles [T, p, p, p] SDF; region [T] bool, True where the input was observed
    (default ``~mask``). A tile holds surface when it has samples on both sides of 0, a sample of exactly 0 counting.
    """
    need_callable(known_empty, "known_empty")
    mask, tiles, region = _known_empty_case()
    got = to_bool_mask(known_empty(mask.copy(), tiles.copy(), region.copy()), 8, "known_empty(mask, tiles, region)")
    expected = apply_known_empty(mask, tiles, region)
    if not np.array_equal(got, expected):
        flat = tiles.reshape(8, -1)
        low, high = flat.min(axis=1), flat.max(axis=1)
        if np.array_equal(got, mask):
            fail("your mask came back unchanged: empty tiles (no surface) inside the observed region must become "
                 "given (False); here tiles 1 and 2 are empty and observed")
        if np.array_equal(got, mask & ~((low > 0) | (high < 0))):
            fail("you gave an empty tile outside the observed region (tile 4): that reads the ground truth of an "
                 "unknown tile; only tiles inside the region may become given")
        if got[6]:
            fail(f"tile 6 was given and must stay given: {POLARITY}, so a known-empty tile becomes False")
        if np.array_equal(got, mask & ~(region & ~((low < 0) & (high > 0)))):
            fail("a tile with a sample of exactly 0 holds surface (tiles 3 and 7): test min <= 0 <= max, not "
                 "min < 0 < max")
        if np.array_equal(got, mask & ~(region & ~(low <= 0))) or np.array_equal(got, mask & ~(region & ~(low < 0))):
            fail("a tile entirely inside (every sample < 0, tile 2) holds no surface either: it is known-empty "
                 "too; a tile holds surface when it has samples on both sides of 0")
        wrong = int(np.flatnonzero(got != expected)[0])
        fail(f"tile {wrong} should be {'unknown (True)' if expected[wrong] else 'given (False)'}: empty tiles of "
             "the region become given, all other tiles keep their mask")
    default = to_bool_mask(known_empty(mask.copy(), tiles.copy()), 8, "known_empty(mask, tiles)")
    if not np.array_equal(default, apply_known_empty(mask, tiles)):
        fail("with region=None the observed region is ~mask (the given tiles), so the mask comes back unchanged")
    again = mask.copy()
    known_empty(again, tiles.copy(), region.copy())
    if not np.array_equal(again, mask):
        fail("you changed the mask passed in (in place); return a new array and leave the input alone")
