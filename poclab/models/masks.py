"""Tile masks for training and evaluating the SLT. Convention (as in MAE): mask = True means unknown (masked).

A mask is a bool array [T^3] over the tokens in row-major [x, y, z] tile order (``tile_coords``), T tiles per axis.
Up is +y, so "bottom" means low y (``docs/conventions.md``).

Training strategies (paper section 3.2, drawn per example with the paper's mixture): ``random`` (35%, every tile
masked with probability ``ratio``, 0.4 in the paper), ``octant`` (21.7%, all but one octant of the tile grid masked),
``half`` (21.7%, one half along one axis masked), ``slice`` (21.7%, all but one axis-aligned layer of tiles masked).
The octant, axis, side and layer are drawn uniformly, or fixed by
:func:`strategy_mask`'s keyword arguments (for showing one of them).

Evaluation tasks (paper section 4): ``Half`` gives the bottom half (j < T/2); ``Oct`` gives the bottom right front
octant (i >= T/2, j < T/2, k >= T/2: "bottom right" in the paper, with +x to the right of a viewer on the +z side;
the paper leaves z open and we take the front); ``R25``/``R50``/``R75`` give exactly round(f * T^3) tiles drawn at
random from ``seed``.

Known-empty tiles. Paper section 3.2: "The known SDF patches (including known empty patches) are handed over as
input". A tile with no surface in it still carries distances to the surfaces around it, so when it lies in the
observed region it is given like any other; a tile outside the observed region stays unknown even when the
ground truth says it is empty, since using that would leak the answer. :func:`apply_known_empty` states this rule
for masks built from what a partial input *shows* rather than from a region (e.g. "tiles the partial scan touches").
"""

from __future__ import annotations

import numpy as np

from poclab.errors import MaskError
from poclab.geometry.tiles import tile_coords

STRATEGIES = ("random", "octant", "half", "slice")
STRATEGY_PROBABILITIES = (0.35, 0.65 / 3, 0.65 / 3, 0.65 / 3)
# The choices each strategy draws, which strategy_mask also accepts as explicit arguments.
STRATEGY_CHOICES = {"random": (), "octant": ("octant",), "half": ("axis", "side"), "slice": ("axis", "layer")}
TASKS = ("Half", "Oct", "R25", "R50", "R75")
GIVEN_FRACTION = {"R25": 0.25, "R50": 0.50, "R75": 0.75}
OCT_GIVEN_HALVES = (1, 0, 1)  # the given octant: high x, low y, high z (1 = upper half of that axis)


def _coords(tiles_per_axis: int) -> np.ndarray:
    t = int(tiles_per_axis)
    if t < 2 or t % 2:
        raise MaskError(f"tiles_per_axis must be an even number >= 2 to form halves and octants, got {tiles_per_axis}")
    return tile_coords(t)  # [T^3, 3]


def _chosen(name: str, value: int | None, drawn: int, count: int) -> int:
    """``drawn`` when ``value`` is None, else ``value`` checked to be an integer in 0..count-1."""
    if value is None:
        return int(drawn)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < count:
        raise MaskError(f"{name} must be an integer in 0..{count - 1}, got {value!r}")
    return int(value)


def strategy_mask(
    strategy: str,
    tiles_per_axis: int,
    rng: np.random.Generator,
    ratio: float = 0.4,
    *,
    axis: int | None = None,
    side: int | None = None,
    layer: int | None = None,
    octant: int | None = None,
) -> np.ndarray:
    """One training mask [T^3] bool (True = masked) of the named strategy.

    The strategy's choices are drawn from ``rng`` unless given (None = draw):
        axis: 0, 1, 2 (x, y, z), for ``half`` and ``slice``.
        side: for ``half``, the masked half along ``axis``: 0 the low half (i < T/2), 1 the high half.
        layer: for ``slice``, the kept layer of tiles along ``axis``, 0..T-1.
        octant: for ``octant``, the kept octant 0..7 = 4 * hx + 2 * hy + hz, where h is 1 for the high half of
            that axis (the octants in row-major [x, y, z] order, like the tokens).
    ``rng`` advances by the same draws whether or not a choice is given, so fixing one choice leaves the others,
    and every later draw from ``rng``, as the seed alone would make them. A choice the strategy does not use
    raises MaskError rather than being ignored.
    """
    if strategy not in STRATEGY_CHOICES:
        raise MaskError(f"unknown masking strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")
    given = {name for name, value in (("axis", axis), ("side", side), ("layer", layer), ("octant", octant))
             if value is not None}
    unused = sorted(given - set(STRATEGY_CHOICES[strategy]))
    if unused:
        uses = ", ".join(STRATEGY_CHOICES[strategy]) or "no choices besides ratio"
        raise MaskError(f"the {strategy!r} strategy takes no {', '.join(unused)} (it uses {uses}); leave it None")
    coords = _coords(tiles_per_axis)
    t = int(tiles_per_axis)
    upper = coords >= t // 2  # [T^3, 3] which half of each axis a tile lies in
    if strategy == "random":
        return rng.random(len(coords)) < ratio
    if strategy == "octant":
        hx, hy, hz = rng.integers(0, 2, size=3)  # the kept octant's half along x, y, z
        kept = _chosen("octant", octant, 4 * hx + 2 * hy + hz, 8)
        return ~np.all(upper == np.array([kept >> 2 & 1, kept >> 1 & 1, kept & 1], dtype=bool), axis=1)
    if strategy == "half":
        drawn_axis, drawn_side = rng.integers(0, 3), rng.integers(0, 2)
        axis, side = _chosen("axis", axis, drawn_axis, 3), _chosen("side", side, drawn_side, 2)
        return upper[:, axis] == bool(side)
    drawn_axis, drawn_layer = rng.integers(0, 3), rng.integers(0, t)  # slice
    axis, layer = _chosen("axis", axis, drawn_axis, 3), _chosen("layer", layer, drawn_layer, t)
    return coords[:, axis] != layer


def draw_strategy(rng: np.random.Generator) -> str:
    """One strategy name drawn with the paper's mixture (35% random, 21.7% each of octant, half, slice)."""
    return STRATEGIES[rng.choice(len(STRATEGIES), p=STRATEGY_PROBABILITIES)]


def sample_training_mask(tiles_per_axis: int, rng: np.random.Generator, ratio: float = 0.4) -> np.ndarray:
    """A training mask [T^3] bool: a strategy drawn from the mixture, then its mask."""
    return strategy_mask(draw_strategy(rng), tiles_per_axis, rng, ratio)


def sample_training_masks(
    batch_size: int, tiles_per_axis: int, rng: np.random.Generator, ratio: float = 0.4
) -> np.ndarray:
    """A batch of independent training masks [B, T^3] bool (``torch.from_numpy`` it for the SLT)."""
    return np.stack([sample_training_mask(tiles_per_axis, rng, ratio) for _ in range(batch_size)])


def task_mask(task: str, tiles_per_axis: int = 4, seed: int = 0) -> np.ndarray:
    """The mask [T^3] bool (True = unknown) of an evaluation task in TASKS; ``seed`` (an integer >= 0) only matters
    for R25/R50/R75, and only there is it checked."""
    coords = _coords(tiles_per_axis)
    upper = coords >= int(tiles_per_axis) // 2
    name = str(task).upper()
    if name == "HALF":
        return upper[:, 1]  # given: the bottom half, low y
    if name == "OCT":
        return ~np.all(upper == np.array(OCT_GIVEN_HALVES, dtype=bool), axis=1)
    if name in GIVEN_FRACTION:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise MaskError(f"the mask seed of {name} must be an integer >= 0, got {seed!r}")
        n = len(coords)
        given = np.random.default_rng(seed).permutation(n)[: round(GIVEN_FRACTION[name] * n)]
        mask = np.ones(n, dtype=bool)
        mask[given] = False
        return mask
    raise MaskError(f"unknown completion task {task!r}; choose one of {', '.join(TASKS)}")


def surface_tiles(tiles: np.ndarray) -> np.ndarray:
    """[T, p, p, p] SDF (float, negative inside) or occupancy (bool, True inside) -> [T] bool: True where the
    tile holds surface, i.e. has both inside and outside samples (an SDF sample of exactly 0 counts as surface)."""
    tiles = np.asarray(tiles)
    if tiles.ndim != 4:
        raise MaskError(f"tiles must have shape [T, p, p, p], got {tiles.shape}")
    flat = tiles.reshape(len(tiles), -1)
    if flat.dtype == bool:
        return flat.any(axis=1) & ~flat.all(axis=1)
    return (flat.min(axis=1) <= 0) & (flat.max(axis=1) >= 0)


def apply_known_empty(mask: np.ndarray, tiles: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """Give the SLT every empty tile of the observed region: -> mask & ~(region & ~surface_tiles(tiles)).

    mask [T] bool, True = unknown; tiles [T, p, p, p] SDF or occupancy tiles; region [T] bool, True where the
    input was observed (default ``~mask``). Tiles outside the region keep what ``mask`` says, so the ground truth
    of an unknown tile is never read. With the default region, i.e. for the region tasks of :func:`task_mask`, the
    mask comes back unchanged: every tile of the observed region, empty or not, is given already, which is the
    paper's protocol. A mask built from what a partial input shows (e.g. True where a partial scan has no surface)
    together with the region the scan covers gets its known-empty tiles turned into given ones.
    """
    mask = np.asarray(mask, dtype=bool)
    region = ~mask if region is None else np.asarray(region, dtype=bool)
    empty = ~surface_tiles(tiles)
    if not (mask.shape == region.shape == empty.shape):
        raise MaskError(
            f"mask {mask.shape}, region {region.shape} and {len(empty)} tiles must all describe the same tiles"
        )
    return mask & ~(region & empty)
