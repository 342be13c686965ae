"""Chairs: a seat, a back, a base (four legs, a swivel pedestal or sled runners) and optional arm rests.

Frame: the seat is centred on the y axis, the back stands at -z, the sitter faces +z. Units: about 1 = 1 m.
"""

from __future__ import annotations

import numpy as np
from manifold3d import Manifold

from poclab.data.shapes.primitives import box, capsule, rod, rounded_box, union, vertical_cylinder

BASES = ("four_legs", "pedestal", "sled")
BACKS = ("solid", "slats", "rails")


def make_chair(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a chair solid and its structural variant name ``"<base>-<back>-<arms|no_arms>"``."""
    width, depth = rng.uniform(0.40, 0.62), rng.uniform(0.38, 0.56)
    seat_y, seat_t = rng.uniform(0.38, 0.52), rng.uniform(0.04, 0.09)
    back_h = rng.uniform(0.28, 0.62)
    base = BASES[rng.choice(3, p=[0.55, 0.25, 0.20])]
    back = BACKS[rng.integers(3)]
    arms = bool(rng.random() < 0.4)

    parts = [rounded_box((0, seat_y, 0), (width, seat_t, depth), rng.uniform(0.005, 0.03))]
    parts += _base(rng, base, width, depth, seat_y)
    parts += _back(rng, back, width, depth, seat_y, back_h)  # from mid-seat so the back fuses with it
    if arms:
        parts += _arms(rng, width, depth, seat_y)
    return union(parts), f"{base}-{back}-{'arms' if arms else 'no_arms'}"


def _base(rng: np.random.Generator, kind: str, width: float, depth: float, seat_y: float) -> list[Manifold]:
    leg_r = rng.uniform(0.016, 0.032)
    if kind == "four_legs":
        splay = rng.uniform(0.0, 0.06)  # how far each foot sits outside its top joint
        inset = rng.uniform(0.03, 0.06)
        legs = []
        for sx in (-1, 1):
            for sz in (-1, 1):
                top = (sx * (width / 2 - inset), seat_y, sz * (depth / 2 - inset))
                foot = (top[0] + sx * splay, 0.0, top[2] + sz * splay)
                legs.append(rod(foot, top, leg_r, leg_r * rng.uniform(1.0, 1.4)))
        return legs
    if kind == "pedestal":
        column = vertical_cylinder((0, 0.06, 0), seat_y - 0.06, rng.uniform(0.025, 0.045))
        n_feet, reach = int(rng.integers(4, 6)), rng.uniform(0.24, 0.34)
        angles = rng.uniform(0, 2 * np.pi) + np.arange(n_feet) * 2 * np.pi / n_feet
        feet = [capsule((0, 0.06, 0), (reach * np.cos(a), leg_r, reach * np.sin(a)), leg_r * 1.2) for a in angles]
        return [column, *feet]
    # Sled: two runners along z joined to the seat by front and back uprights on each side.
    parts = []
    for sx in (-1, 1):
        x = sx * (width / 2 - 0.03)
        front, back = depth / 2 + rng.uniform(0.0, 0.05), -depth / 2 - rng.uniform(0.0, 0.05)
        parts += [capsule((x, leg_r, back), (x, leg_r, front), leg_r),
                  capsule((x, leg_r, front), (x, seat_y, depth / 2 - 0.04), leg_r),
                  capsule((x, leg_r, back), (x, seat_y, -depth / 2 + 0.04), leg_r)]
    return parts


def _back(rng: np.random.Generator, kind: str, width: float, depth: float, y0: float, height: float) -> list[Manifold]:
    thick = rng.uniform(0.03, 0.06)
    z = -depth / 2 + thick / 2
    tilt = rng.uniform(0.0, 0.12)  # the top of the back leans this far towards -z
    top = (0.0, y0 + height, z - tilt)
    if kind == "solid":
        panel = rounded_box((0, height / 2, 0), (width, height, thick), rng.uniform(0.005, 0.03))
        return [_lean(panel, y0, z, height, tilt)]
    post_r = rng.uniform(0.016, 0.026)
    parts = [capsule((sx * (width / 2 - post_r), y0 - 0.02, z), (sx * (width / 2 - post_r), top[1], top[2]), post_r)
             for sx in (-1, 1)]
    rail_h = rng.uniform(0.05, 0.12)
    parts.append(_lean(box((0, height - rail_h / 2, 0), (width, rail_h, thick)), y0, z, height, tilt))
    if kind == "slats":
        n = int(rng.integers(2, 6))
        for x in np.linspace(-width / 2, width / 2, n + 2)[1:-1]:
            parts.append(capsule((x, y0, z), (x, top[1] - rail_h / 2, top[2] + tilt * rail_h / height), post_r * 0.8))
    else:
        for frac in rng.uniform(0.25, 0.6, size=int(rng.integers(1, 3))):
            parts.append(_lean(box((0, frac * height, 0), (width, rail_h * 0.6, thick * 0.8)), y0, z, height, tilt))
    return parts


def _lean(part: Manifold, y0: float, z: float, height: float, tilt: float) -> Manifold:
    """Place a back part built with its foot at the origin: tilt it back by ``tilt`` over ``height``, move to (y0, z)."""
    angle = np.degrees(np.arctan2(tilt, height))
    return part.rotate((-angle, 0.0, 0.0)).translate((0.0, y0, z))


def _arms(rng: np.random.Generator, width: float, depth: float, y0: float) -> list[Manifold]:
    arm_h, r = rng.uniform(0.16, 0.26), rng.uniform(0.015, 0.025)
    parts = []
    for sx in (-1, 1):
        x = sx * (width / 2 - r)
        front = depth / 2 - rng.uniform(0.02, 0.08)
        parts += [capsule((x, y0, front), (x, y0 + arm_h, front), r),
                  rounded_box((x, y0 + arm_h, 0.0), (2.2 * r, 1.6 * r, depth), r * 0.7)]
    return parts
