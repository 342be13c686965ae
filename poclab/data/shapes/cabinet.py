"""Cabinets and shelves: an open bookshelf, a cupboard with doors and knobs, or a chest of drawers with pulls,
standing on a plinth or on legs.

Frame: the front faces +z, width along x. The carcass is a box with its inside carved out by a boolean difference.
Units: about 1 = 1 m.
"""

from __future__ import annotations

import numpy as np
from manifold3d import Manifold

from poclab.data.shapes.primitives import box, difference, rod, rounded_box, union

KINDS = ("bookshelf", "doors", "drawers")
FEET = ("plinth", "legs")


def make_cabinet(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a cabinet solid and its variant name ``"<kind>-<feet>"``."""
    kind = KINDS[rng.integers(3)]
    feet = FEET[rng.integers(2)]
    width, depth = rng.uniform(0.5, 1.2), rng.uniform(0.3, 0.55)
    height = rng.uniform(0.6, 1.9) if kind == "bookshelf" else rng.uniform(0.5, 1.3)
    board = rng.uniform(0.025, 0.045)
    foot_h = rng.uniform(0.05, 0.2)
    y0 = foot_h

    outer = box((0, y0 + height / 2, 0), (width, height, depth))
    parts: list[Manifold] = []
    n_levels = max(2, int(round(height / rng.uniform(0.25, 0.4))))
    level_h = (height - board) / n_levels
    if kind == "bookshelf":
        # Carve one open compartment per level; the boards between them are what is left of the box.
        # Cavities poke out of the front (and, without a back board, out of the back) so no faces are coplanar.
        back = rng.uniform(0.01, 0.02) if rng.random() < 0.7 else 0.0
        z_lo, z_hi = (-depth / 2 + back if back else -depth / 2 - 0.05), depth / 2 + 0.05
        cavities = [box((0, y0 + board + (i + 0.5) * level_h - board / 2, (z_lo + z_hi) / 2),
                        (width - 2 * board, level_h - board, z_hi - z_lo)) for i in range(n_levels)]
        parts.append(difference(outer, cavities))
    else:
        parts.append(outer)
        gap = 0.006
        front_z = depth / 2 + 0.004  # fronts are sunk halfway into the carcass so they fuse with it
        if kind == "doors":
            n_doors = 1 if width < 0.7 else 2
            door_w = (width - 2 * board) / n_doors
            for i in range(n_doors):
                x = -width / 2 + board + (i + 0.5) * door_w
                parts.append(box((x, y0 + height / 2, front_z), (door_w - gap, height - 2 * board, 0.016)))
                knob_x = x + (0.35 if i == 0 else -0.35) * door_w  # knobs next to the meeting edge
                parts.append(rod((knob_x, y0 + height * 0.55, front_z), (knob_x, y0 + height * 0.55, front_z + 0.04),
                                 0.015, segments=12))
        else:
            for i in range(n_levels):
                y = y0 + board + (i + 0.5) * level_h
                parts.append(rounded_box((0, y, front_z), (width - 2 * board, level_h - gap, 0.016), 0.004))
                pull_w = rng.uniform(0.1, 0.3) * width
                parts += [rod((sx * pull_w / 2, y, front_z), (sx * pull_w / 2, y, front_z + 0.035), 0.008, segments=8)
                          for sx in (-1, 1)]
                parts.append(rod((-pull_w / 2, y, front_z + 0.035), (pull_w / 2, y, front_z + 0.035), 0.01,
                                 segments=8))
    if kind == "bookshelf" or rng.random() < 0.4:  # a top with an overhang
        overhang = rng.uniform(0.0, 0.04)
        # Sunk a quarter board into the carcass so the two fuse instead of touching along a face.
        parts.append(box((0, y0 + height + board / 4, 0.0), (width + 2 * overhang, board, depth + overhang)))
    if feet == "plinth":
        parts.append(box((0, foot_h / 2, -0.01), (width - 0.04, foot_h + 0.01, depth - 0.04)))
    else:
        leg = rng.uniform(0.02, 0.035)
        parts += [rod((sx * (width / 2 - 2 * leg), 0, sz * (depth / 2 - 2 * leg)),
                      (sx * (width / 2 - 2 * leg), y0 + 0.01, sz * (depth / 2 - 2 * leg)), leg * 0.7, leg, 12)
                  for sx in (-1, 1) for sz in (-1, 1)]
    return union(parts), f"{kind}-{feet}"
