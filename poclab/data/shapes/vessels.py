"""Vessels turned on a lathe: vases (bottle, bowl, amphora with handles, straight cylinder) and mugs.

Both are revolved wall profiles: an outer radius curve r(y), a lip, the same curve moved inwards by the wall
thickness, and a solid floor. Units: about 1 = 30 cm.
"""

from __future__ import annotations

import numpy as np
from manifold3d import CrossSection, Manifold
from scipy.interpolate import PchipInterpolator

from poclab.data.shapes.primitives import capsule, revolve_profile, union

VASE_KINDS = ("bottle", "bowl", "amphora", "cylinder")
MUG_BODIES = ("straight", "tapered", "barrel")
MUG_HANDLES = ("round", "square")


def wall_profile(heights: np.ndarray, radii: np.ndarray, wall: float, floor: float, samples: int = 24) -> np.ndarray:
    """(K, 2) closed (r, y) outline of a vessel wall from control radii at control heights (both increasing in y).

    The outer curve is a monotone cubic (PCHIP) through the controls, so it never overshoots into a negative
    radius; the inner curve is the outer one moved in by ``wall``, ending at the floor of thickness ``floor``.
    """
    curve = PchipInterpolator(heights, radii)
    y = np.linspace(heights[0], heights[-1], samples)
    outer = np.stack([curve(y), y], axis=1)
    y_in = np.linspace(heights[-1], heights[0] + floor, samples)
    inner = np.stack([np.maximum(curve(y_in) - wall, 0.3 * wall), y_in], axis=1)
    return np.concatenate([[[0.0, heights[0]]], outer, inner, [[0.0, heights[0] + floor]]])


def make_vase(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a vase solid and its variant name (one of :data:`VASE_KINDS`)."""
    kind = VASE_KINDS[rng.integers(4)]
    height = rng.uniform(0.7, 1.3)
    if kind == "bowl":
        height *= 0.45
    t = np.linspace(0.0, 1.0, 5)
    belly = rng.uniform(0.25, 0.45)
    if kind == "bottle":
        radii = belly * np.array([0.7, 1.0, rng.uniform(0.7, 1.0), rng.uniform(0.25, 0.4), rng.uniform(0.3, 0.45)])
    elif kind == "bowl":
        radii = belly * np.array([0.45, rng.uniform(0.8, 1.0), 1.15, 1.3, rng.uniform(1.3, 1.45)])
    elif kind == "amphora":
        radii = belly * np.array([0.45, 1.0, rng.uniform(0.8, 1.0), 0.45, rng.uniform(0.5, 0.65)])
    else:
        radii = belly * (0.8 + rng.uniform(-0.08, 0.08, size=5))
    wall = rng.uniform(0.025, 0.045)
    body = revolve_profile(wall_profile(t * height, radii, wall, floor=2 * wall), segments=40)
    if kind != "amphora":
        return body, kind
    # Two handles from the shoulder to the neck, on opposite sides (x = +-r).
    curve = PchipInterpolator(t * height, radii)
    y_low, y_high = 0.55 * height, 0.9 * height
    r_low, r_high = float(curve(y_low)) - wall, float(curve(y_high)) - wall
    bulge = max(r_low, r_high) + rng.uniform(0.08, 0.16)
    thick = rng.uniform(0.02, 0.03)
    handles = []
    for sx in (-1, 1):
        knee = (sx * bulge, y_high + 0.04, 0)
        handles += [capsule((sx * r_high, y_high, 0), knee, thick), capsule(knee, (sx * r_low, y_low, 0), thick)]
    return union([body, *handles]), kind


def make_mug(rng: np.random.Generator) -> tuple[Manifold, str]:
    """Return a mug solid (handle on +x) and its variant name ``"<body>-<handle>"``."""
    body_kind = MUG_BODIES[rng.integers(3)]
    handle_kind = MUG_HANDLES[rng.integers(2)]
    height, radius = rng.uniform(0.8, 1.2), rng.uniform(0.35, 0.55)
    t = np.linspace(0.0, 1.0, 4)
    if body_kind == "straight":
        radii = radius * np.ones(4)
    elif body_kind == "tapered":
        radii = radius * np.linspace(rng.uniform(0.7, 0.85), 1.0, 4)
    else:
        radii = radius * np.array([0.85, 1.0, 1.0, 0.85])
    wall = rng.uniform(0.035, 0.06)
    body = revolve_profile(wall_profile(t * height, radii, wall, floor=1.5 * wall), segments=48)

    # Handle ends sit on the body wall at 25% and 80% of the height, dipped a little into the wall so they fuse.
    y_low, y_high = 0.2 * height, 0.8 * height
    attach = min(radii) - 0.3 * wall
    reach = rng.uniform(0.22, 0.38)
    thick = rng.uniform(0.04, 0.07)
    if handle_kind == "round":
        # A half torus in the (x, y) plane: revolve a circle by 180 degrees about the z axis.
        ring_r = (y_high - y_low) / 2
        ring = Manifold.revolve(CrossSection.circle(thick, 16).translate((ring_r, 0.0)), 24, 180.0)
        handle = ring.rotate((0.0, 0.0, -90.0)).scale((reach / ring_r, 1.0, 1.0))
        handle = handle.translate((attach, (y_low + y_high) / 2, 0.0))
    else:
        out = attach + reach
        handle = union([capsule((attach, y_high, 0), (out, y_high, 0), thick),
                        capsule((out, y_high, 0), (out, y_low, 0), thick),
                        capsule((out, y_low, 0), (attach, y_low, 0), thick)])
    return union([body, handle]), f"{body_kind}-{handle_kind}"
