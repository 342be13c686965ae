"""Airplanes: a revolved fuselage, swept or straight wings set low, mid or high, a conventional, T- or twin tail,
and zero, two or four engine nacelles.

Frame: the fuselage runs along z with the nose at +z, wings span x, up is +y. Units: about 1 = the fuselage length.
"""

from __future__ import annotations

import numpy as np
from manifold3d import Manifold

from poclab.data.shapes.primitives import revolve_profile, rod, slab, union

WING_POSITIONS = ("low", "mid", "high")
TAILS = ("conventional", "t_tail", "twin")


def make_airplane(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return an airplane solid and its variant name ``"<wing position>-<tail>-<n>eng"``."""
    radius = rng.uniform(0.035, 0.065)
    wing_pos = WING_POSITIONS[rng.integers(3)]
    tail = TAILS[rng.choice(3, p=[0.5, 0.3, 0.2])]
    n_engines = int(rng.choice([0, 2, 4], p=[0.25, 0.5, 0.25]))

    parts = [_fuselage(rng, radius)]
    span = rng.uniform(0.35, 0.6)  # half span
    root, tip = rng.uniform(0.15, 0.25), rng.uniform(0.04, 0.1)
    sweep = rng.uniform(0.0, 0.25)  # how far the tip's leading edge trails the root's
    wing_z = rng.uniform(0.0, 0.1)  # leading edge at the root
    wing_y = {"low": -0.7, "mid": 0.0, "high": 0.7}[wing_pos] * radius
    thick = rng.uniform(0.014, 0.022)
    for sx in (-1, 1):
        parts.append(slab([(0, wing_y, wing_z), (0, wing_y, wing_z - root),
                           (sx * span, wing_y, wing_z - sweep - tip), (sx * span, wing_y, wing_z - sweep)], thick))
    for frac in np.linspace(0.3, 0.7, n_engines // 2):
        for sx in (-1, 1):
            x = sx * frac * span
            lead = wing_z - sweep * frac + 0.05
            nacelle_r = rng.uniform(0.7, 0.9) * radius * 0.5
            y = wing_y - nacelle_r - thick / 2
            parts += [rod((x, y, lead - 0.14), (x, y, lead), nacelle_r * 0.8, nacelle_r, segments=16),
                      rod((x, y + nacelle_r * 0.5, lead - 0.08), (x, wing_y, lead - 0.1), nacelle_r * 0.3, segments=8)]
    parts += _tail(rng, tail, radius, thick * 0.8)
    return union(parts), f"{wing_pos}-{tail}-{n_engines}eng"


def _fuselage(rng: np.random.Generator, radius: float) -> Manifold:
    """A body of revolution about z from the tail (z = -0.5) to the nose (z = +0.5)."""
    nose, tail = rng.uniform(0.08, 0.18), rng.uniform(0.2, 0.35)
    tail_r = radius * rng.uniform(0.15, 0.35)
    u = np.linspace(0.0, 1.0, 8)
    # (r, y) outline with y as the body axis, from the tail (y = -0.5) to the nose (y = +0.5).
    tail_curve = np.stack([tail_r + (radius - tail_r) * (1 - (1 - u) ** 2), -0.5 + tail * u], axis=1)
    nose_curve = np.stack([radius * np.sqrt(1 - u[:-1] ** 2), 0.5 - nose * (1 - u[:-1])], axis=1)  # elliptic nose
    profile = np.concatenate([[[0.0, -0.5]], tail_curve, nose_curve, [[0.0, 0.5]]])
    body = revolve_profile(profile, segments=24)
    return body.rotate((90.0, 0.0, 0.0))  # body axis +y -> +z


def _tail(rng: np.random.Generator, kind: str, radius: float, thick: float) -> list[Manifold]:
    z_end = -0.48
    fin_h, fin_root = rng.uniform(0.1, 0.18), rng.uniform(0.1, 0.16)
    fin_sweep = rng.uniform(0.03, 0.1)
    stab_span, stab_root = rng.uniform(0.12, 0.22), rng.uniform(0.07, 0.11)
    y_base = radius * 0.2
    parts = []
    fins_x = (-0.6 * stab_span, 0.6 * stab_span) if kind == "twin" else (0.0,)
    stab_y = y_base + fin_h if kind == "t_tail" else y_base
    for x in fins_x:
        y0 = stab_y if kind == "twin" else y_base
        parts.append(slab([(x, y0, z_end + fin_root), (x, y0, z_end), (x, y0 + fin_h, z_end - fin_sweep * 0.3),
                           (x, y0 + fin_h, z_end + fin_root * 0.4 - fin_sweep * 0.3)], thick))
    for sx in (-1, 1):
        parts.append(slab([(0, stab_y, z_end + stab_root), (0, stab_y, z_end),
                           (sx * stab_span, stab_y, z_end - 0.03), (sx * stab_span, stab_y, z_end + stab_root * 0.5)],
                          thick))
    return parts
