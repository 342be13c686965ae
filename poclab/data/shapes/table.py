"""Tables: a rectangular or round top on four legs, a pedestal or two trestles, with optional apron and shelf.

Frame: the top is centred on the y axis; the long side of a rectangular top runs along x. Units: about 1 = 1 m.
"""

from __future__ import annotations

import numpy as np
from manifold3d import Manifold

from poclab.data.shapes.primitives import box, rod, rounded_box, union, vertical_cylinder

SUPPORTS = ("four_legs", "pedestal", "trestle")


def make_table(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a table solid and its structural variant name ``"<rect|round>-<support>"``."""
    height, top_t = rng.uniform(0.45, 0.80), rng.uniform(0.03, 0.07)
    round_top = bool(rng.random() < 0.4)
    if round_top:
        radius = rng.uniform(0.35, 0.70)
        half_x = half_z = radius / np.sqrt(2)  # legs sit on the inscribed square
        top = vertical_cylinder((0, height - top_t, 0), top_t, radius, segments=48)
        support = SUPPORTS[rng.choice(2)]  # a trestle under a round top looks wrong
    else:
        half_x, half_z = rng.uniform(0.40, 0.95), rng.uniform(0.25, 0.50)
        top = rounded_box((0, height - top_t / 2, 0), (2 * half_x, top_t, 2 * half_z), rng.uniform(0.004, 0.025))
        support = SUPPORTS[rng.choice(3, p=[0.6, 0.2, 0.2])]
    under = height - top_t / 2  # supports reach into the top so the union fuses them
    parts = [top]
    if support == "four_legs":
        parts += _four_legs(rng, half_x, half_z, under, square=round_top)
    elif support == "pedestal":
        parts += _pedestal(rng, min(half_x, half_z), under)
    else:
        parts += _trestles(rng, half_x, half_z, under)
    return union(parts), f"{'round' if round_top else 'rect'}-{support}"


def _four_legs(rng: np.random.Generator, half_x: float, half_z: float, under: float, square: bool) -> list[Manifold]:
    leg = rng.uniform(0.025, 0.05)
    inset = rng.uniform(0.02, 0.08)
    x, z = half_x - inset - leg, half_z - inset - leg
    tapered = rng.random() < 0.5
    parts = []
    for sx in (-1, 1):
        for sz in (-1, 1):
            if tapered:
                parts.append(rod((sx * x, 0, sz * z), (sx * x, under, sz * z), leg * 0.6, leg, segments=12))
            else:
                parts.append(box((sx * x, under / 2, sz * z), (2 * leg, under, 2 * leg)))
    if rng.random() < 0.6:  # an apron: rails just under the top that stiffen the legs
        apron = rng.uniform(0.05, 0.12)
        parts += [box((0, under - apron / 2, sz * z), (2 * x, apron, leg)) for sz in (-1, 1)]
        parts += [box((sx * x, under - apron / 2, 0), (leg, apron, 2 * z)) for sx in (-1, 1)]
    if rng.random() < 0.35:  # a low shelf between the legs
        shelf_y = rng.uniform(0.12, 0.3) * under
        parts.append(box((0, shelf_y, 0), (2 * x, rng.uniform(0.02, 0.04), 2 * z)))
    return parts


def _pedestal(rng: np.random.Generator, half: float, under: float) -> list[Manifold]:
    column_r = rng.uniform(0.04, 0.09)
    base_r, base_t = rng.uniform(0.5, 0.9) * half, rng.uniform(0.03, 0.06)
    parts = [vertical_cylinder((0, 0, 0), under, column_r, column_r * rng.uniform(0.6, 1.0))]
    if rng.random() < 0.5:
        parts.append(vertical_cylinder((0, 0, 0), base_t, base_r, base_r * 0.85, segments=48))
    else:  # a cross of feet
        parts += [box((0, base_t / 2, 0), (2 * base_r, base_t, 2.5 * column_r)),
                  box((0, base_t / 2, 0), (2.5 * column_r, base_t, 2 * base_r))]
    return parts


def _trestles(rng: np.random.Generator, half_x: float, half_z: float, under: float) -> list[Manifold]:
    thick, x = rng.uniform(0.03, 0.06), half_x * rng.uniform(0.6, 0.85)
    foot_h = rng.uniform(0.04, 0.08)
    parts = []
    for sx in (-1, 1):
        parts += [box((sx * x, under / 2, 0), (thick, under, rng.uniform(0.08, 0.2))),
                  box((sx * x, foot_h / 2, 0), (thick * 1.5, foot_h, 1.8 * half_z))]
    parts.append(box((0, under * rng.uniform(0.25, 0.6), 0), (2 * x, rng.uniform(0.05, 0.1), thick)))
    return parts
