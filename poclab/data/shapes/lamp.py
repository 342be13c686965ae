"""Lamps: a table lamp (base, stem, conical shade), a floor lamp (tall stem, tripod or disc foot) and an
articulated desk lamp (two arm segments and a cone head).

Shades are revolved shells open at the bottom and top, joined to the stem by spokes. Units: about 1 = 1 m.
"""

from __future__ import annotations

import numpy as np
from manifold3d import Manifold

from poclab.data.shapes.primitives import capsule, revolve_profile, rod, union, vertical_cylinder

KINDS = ("table", "floor", "desk_arm")


def make_lamp(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a lamp solid and its structural variant name (one of :data:`KINDS`, plus the foot for floor lamps)."""
    kind = KINDS[rng.integers(3)]
    if kind == "desk_arm":
        return _desk_lamp(rng), kind
    if kind == "table":
        base_r = rng.uniform(0.08, 0.16)
        base_h = rng.uniform(0.02, 0.25)
        # A base that is either a flat disc or a bulbous turned body (a revolved profile with a waist).
        if base_h > 0.1:
            profile = [(0, 0), (base_r * 0.8, 0), (base_r, base_h * 0.4), (base_r * 0.4, base_h), (0, base_h)]
            base = revolve_profile(np.array(profile), fillet=0.01)
        else:
            base = vertical_cylinder((0, 0, 0), base_h, base_r, base_r * 0.9)
        stem_top = base_h + rng.uniform(0.15, 0.35)
        foot, parts = "", [base]
    else:
        stem_top = rng.uniform(1.2, 1.7)
        tripod = bool(rng.random() < 0.5)
        foot = "-tripod" if tripod else "-disc"
        if tripod:
            spread = rng.uniform(0.18, 0.3)
            angles = rng.uniform(0, 2 * np.pi) + np.arange(3) * 2 * np.pi / 3
            parts = [capsule((spread * np.cos(a), 0.015, spread * np.sin(a)), (0, 0.35, 0), 0.015) for a in angles]
        else:
            r = rng.uniform(0.12, 0.2)
            parts = [vertical_cylinder((0, 0, 0), 0.03, r, r * 0.9)]
    stem_r = rng.uniform(0.008, 0.018)
    parts.append(vertical_cylinder((0, 0, 0), stem_top + 0.02, stem_r, segments=12))
    parts += _shade(rng, stem_top, scale=1.0 if kind == "table" else 1.3)
    return union(parts), kind + foot


def _shade(rng: np.random.Generator, stem_top: float, scale: float) -> list[Manifold]:
    """A conical or drum shell hanging from spokes at the stem's top (``scale`` enlarges floor-lamp shades)."""
    r_bottom = rng.uniform(0.12, 0.22) * scale
    r_top = r_bottom * rng.uniform(0.45, 1.0)
    height, wall = rng.uniform(0.14, 0.28) * scale, rng.uniform(0.012, 0.02)
    y1 = stem_top + 0.012  # the top ring is level with the stem's top, where the spokes hold it
    y0 = y1 - height
    profile = np.array([(r_bottom, y0), (r_top, y1), (r_top - wall, y1), (r_bottom - wall, y0)])
    shade = revolve_profile(profile, segments=40)
    n_spokes = int(rng.integers(3, 5))
    spoke_r = r_top - wall / 2
    spokes = [rod((0, stem_top, 0), (spoke_r * np.cos(a), stem_top, spoke_r * np.sin(a)), 0.006, segments=8)
              for a in np.arange(n_spokes) * 2 * np.pi / n_spokes]
    spokes.append(rod((0, stem_top - 0.01, 0), (0, stem_top + 0.01, 0), 0.03, segments=12))  # the bulb holder
    return [shade, *spokes]


def _desk_lamp(rng: np.random.Generator) -> Manifold:
    base_r, base_h = rng.uniform(0.07, 0.12), rng.uniform(0.02, 0.04)
    r = rng.uniform(0.008, 0.014)
    lower, upper = rng.uniform(0.25, 0.42), rng.uniform(0.22, 0.4)
    a1 = np.radians(rng.uniform(55, 85))  # the lower arm rises steeply...
    a2 = np.radians(rng.uniform(-20, 30))  # ...the upper arm reaches forward
    elbow = np.array([lower * np.cos(a1), base_h + lower * np.sin(a1), 0.0])
    wrist = elbow + np.array([upper * np.cos(a2), upper * np.sin(a2), 0.0])
    head_len, head_r = rng.uniform(0.08, 0.14), rng.uniform(0.05, 0.09)
    tip = wrist + np.array([0.0, -head_len, 0.0])
    # The cone head: a revolved shell pointing down, open at the bottom, closed at the top.
    wall = 0.012
    profile = np.array([(0, 0), (0.02, 0), (head_r, -head_len), (head_r - wall, -head_len), (0.02 - wall, -wall),
                        (0, -wall)])
    head = revolve_profile(profile, segments=32).translate(tuple(wrist))
    parts = [vertical_cylinder((0, 0, 0), base_h, base_r),
             capsule((0, base_h, 0), elbow, r), capsule(elbow, wrist, r),
             head, capsule(wrist, (tip + wrist) / 2, r * 0.8)]
    return union(parts)
