"""Mechanical parts in the spirit of the ABC CAD data set: flanged hubs, L-brackets, gears and boss plates,
with bolt holes, bosses, ribs and filleted corners.

Fillets come from rounding the 2-D outline before revolving or extruding it (close then open with round joins),
so a hub meets its flange in a true circular fillet. Units: about 1 = 10 cm.
"""

from __future__ import annotations

import numpy as np
from manifold3d import CrossSection, Manifold

from poclab.data.shapes.primitives import (box, difference, extrude_xy, extrude_xz, revolve_profile, rod,
                                          round_corners, union, vertical_cylinder)

KINDS = ("flange", "bracket", "gear", "boss_plate")


def make_mechanical(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a mechanical part and its variant name (one of :data:`KINDS`)."""
    kind = KINDS[rng.integers(4)]
    return {"flange": _flange, "bracket": _bracket, "gear": _gear, "boss_plate": _boss_plate}[kind](rng), kind


def _bolt_circle(n: int, radius: float, hole_r: float, y0: float, y1: float, phase: float = 0.0) -> list[Manifold]:
    """``n`` vertical through-hole cutters on a circle, reaching past ``y0`` and ``y1``."""
    angles = phase + np.arange(n) * 2 * np.pi / n
    return [vertical_cylinder((radius * np.cos(a), y0 - 0.1, radius * np.sin(a)), y1 - y0 + 0.2, hole_r, segments=16)
            for a in angles]


def _flange(rng: np.random.Generator) -> Manifold:
    """A disc flange with a raised hub, a filleted hub/flange junction, a bore and a bolt circle."""
    flange_r, flange_t = rng.uniform(0.6, 1.0), rng.uniform(0.1, 0.2)
    hub_r = flange_r * rng.uniform(0.35, 0.55)
    hub_h = rng.uniform(0.25, 0.7)
    bore_r = hub_r * rng.uniform(0.4, 0.7)
    # The bore is part of the profile (r from bore_r outwards), so the fillet rounds its edges too.
    profile = np.array([(bore_r, 0), (flange_r, 0), (flange_r, flange_t), (hub_r, flange_t),
                        (hub_r, flange_t + hub_h), (bore_r, flange_t + hub_h)])
    part = revolve_profile(profile, segments=48, fillet=rng.uniform(0.02, 0.05))
    n_holes = int(rng.integers(3, 9))
    hole_r = min(0.35 * (flange_r - hub_r), rng.uniform(0.04, 0.09))
    holes = _bolt_circle(n_holes, (flange_r + hub_r) / 2 + 0.02, hole_r, 0.0, flange_t, rng.uniform(0, np.pi))
    return difference(part, holes)


def _bracket(rng: np.random.Generator) -> Manifold:
    """An L-bracket: an L outline with a filleted inner corner extruded along z, with holes in both legs."""
    base_l, wall_h = rng.uniform(0.8, 1.4), rng.uniform(0.6, 1.2)
    t = rng.uniform(0.1, 0.18)
    width = rng.uniform(0.4, 0.8)
    outline = CrossSection([np.array([(0, 0), (base_l, 0), (base_l, t), (t, t), (t, wall_h), (0, wall_h)])])
    outline = round_corners(outline, rng.uniform(0.02, 0.06))
    part = extrude_xy(outline, -width / 2, width / 2)
    parts = [part]
    if rng.random() < 0.6:  # a triangular stiffening rib in the middle
        # Its corners sit inside the base and the wall, so the union fuses the rib along both edges.
        rib = CrossSection([np.array([(t / 2, t / 2), (t + 0.6 * (base_l - t), t / 2), (t / 2, t + 0.6 * (wall_h - t))])])
        rib_t = t * 0.7
        parts.append(extrude_xy(rib, -rib_t / 2, rib_t / 2))
    hole_r = rng.uniform(0.04, 0.08)
    holes = []
    for sz in (-1, 1):
        z = sz * width * 0.28
        x = t + (base_l - t) * rng.uniform(0.55, 0.8)
        holes.append(rod((x, -0.1, z), (x, t + 0.1, z), hole_r))
        y = t + (wall_h - t) * rng.uniform(0.55, 0.8)
        holes.append(rod((-0.1, y, z), (t + 0.1, y, z), hole_r))
    return difference(union(parts), holes)


def _gear(rng: np.random.Generator) -> Manifold:
    """A spur-gear-like disc: trapezoidal teeth, a hub boss, a keyed bore and lightening holes."""
    n_teeth = int(rng.integers(10, 28))
    root_r = rng.uniform(0.6, 1.0)
    tooth_h = root_r * rng.uniform(0.08, 0.16)
    pitch = 2 * np.pi / n_teeth
    # Per tooth: root, flank up, tip land, flank down (angles in units of the tooth pitch).
    # One tooth per pitch: rising flank, tip land, falling flank, then the root land up to the next tooth.
    marks = np.array([0.0, 0.15, 0.45, 0.6]) * pitch
    radii = np.array([root_r, root_r + tooth_h, root_r + tooth_h, root_r])
    angles = (np.arange(n_teeth)[:, None] * pitch + marks[None, :]).ravel()
    rr = np.tile(radii, n_teeth)
    outline = CrossSection([np.stack([rr * np.cos(angles), rr * np.sin(angles)], axis=1)])
    thick = rng.uniform(0.12, 0.25)
    disc = extrude_xz(round_corners(outline, 0.01), 0.0, thick)
    hub_r, hub_h = root_r * rng.uniform(0.25, 0.4), thick + rng.uniform(0.05, 0.25)
    bore_r = hub_r * rng.uniform(0.35, 0.6)
    parts = [disc, vertical_cylinder((0, 0, 0), hub_h, hub_r)]
    cutters = [vertical_cylinder((0, -0.1, 0), hub_h + 0.2, bore_r, segments=24),
               box((bore_r, hub_h / 2, 0), (bore_r * 0.6, hub_h + 0.2, bore_r * 0.5))]  # the key way
    if rng.random() < 0.7:
        n_holes = int(rng.integers(3, 7))
        web = (root_r + hub_r) / 2
        hole_r = min(0.3 * (root_r - hub_r), 1.5 * web / n_holes)  # keep the spokes between holes solid
        cutters += _bolt_circle(n_holes, web, hole_r, 0.0, thick)
    return difference(union(parts), cutters)


def _boss_plate(rng: np.random.Generator) -> Manifold:
    """A rounded rectangular plate with cylindrical bosses (each with a hole) and corner mounting holes."""
    length, width, t = rng.uniform(1.0, 1.8), rng.uniform(0.6, 1.1), rng.uniform(0.08, 0.16)
    corner = rng.uniform(0.05, 0.2)
    outline = round_corners(CrossSection.square((length, width), center=True), corner)
    plate = extrude_xz(outline, 0.0, t)
    n_bosses = int(rng.integers(1, 4))
    xs = np.linspace(-length / 4, length / 4, n_bosses) if n_bosses > 1 else np.array([0.0])
    boss_r = min(rng.uniform(0.1, 0.22), 0.9 * length / (4 * max(n_bosses, 2)) + 0.05)
    boss_h = rng.uniform(0.15, 0.5)
    fillet = rng.uniform(0.02, 0.05)
    # Each boss stands on a thin collar sunk into the plate; closing the outline turns the collar into a fillet.
    boss_profile = np.array([(0, t - 0.02), (boss_r + fillet, t - 0.02), (boss_r + fillet, t), (boss_r, t),
                             (boss_r, t + boss_h), (0, t + boss_h)])
    boss = revolve_profile(boss_profile, segments=32, fillet=fillet * 0.9, round_convex=False)
    parts = [plate] + [boss.translate((float(x), 0.0, 0.0)) for x in xs]
    hole_r = boss_r * rng.uniform(0.35, 0.6)
    cutters = [vertical_cylinder((float(x), -0.1, 0), t + boss_h + 0.2, hole_r, segments=20) for x in xs]
    mount_r = rng.uniform(0.03, 0.06)
    inset = corner + mount_r + 0.03
    cutters += [vertical_cylinder((sx * (length / 2 - inset), -0.1, sz * (width / 2 - inset)), t + 0.2, mount_r, segments=16)
                for sx in (-1, 1) for sz in (-1, 1)]
    return difference(union(parts), cutters)
