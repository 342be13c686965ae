"""Tile masks from a cut plane: "I have the part of the object below this plane, complete the rest".

A plane is given by a unit ``normal`` n and an ``offset`` c in cube units: the points x with n . x = c. The *given*
side is n . x < c (below the plane when n = +y, since +y is up; ``docs/conventions.md``). The model sees whole
tiles, so a tile is given exactly when its centre lies on the given side; moving the plane therefore changes the mask
only when it passes a tile centre (every 2/T cube units along an axis, 0.5 for 4 x 4 x 4 tiles).

Masks follow :mod:`poclab.models.masks`: (T^3,) bool in token order, True = unknown. The plane ``y = 0`` gives the
bottom half, the paper's ``Half`` task.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from poclab.errors import MaskError
from poclab.geometry.tiles import tile_bounds

AXIS_NORMALS = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def plane_normal(normal: str | Sequence[float]) -> np.ndarray:
    """(3,) float64 unit normal from an axis name (``"x"``, ``"-y"``, ...) or any non-zero 3-vector."""
    if isinstance(normal, str):
        name = normal.strip().lower()
        sign = -1.0 if name.startswith("-") else 1.0
        axis = name.lstrip("+-")
        if axis not in AXIS_NORMALS:
            raise MaskError(f"unknown plane normal {normal!r}; use 'x', 'y', 'z' (optionally '-y' etc.) or a 3-vector")
        return sign * np.array(AXIS_NORMALS[axis])
    vector = np.asarray(normal, dtype=np.float64)
    length = float(np.linalg.norm(vector)) if vector.shape == (3,) else 0.0
    if not np.isfinite(length) or length == 0.0:
        raise MaskError(f"a plane normal must be a finite, non-zero 3-vector, got {normal!r}")
    return vector / length


def tilted_normal(axis: str, tilt_deg: float = 0.0, toward: str = "x") -> np.ndarray:
    """The unit normal of ``axis`` rotated by ``tilt_deg`` degrees toward the axis ``toward`` (for a slider)."""
    base, other = plane_normal(axis), plane_normal(toward)
    if abs(float(base @ other)) > 1e-9:
        raise MaskError(f"tilt direction {toward!r} must be perpendicular to the plane's axis {axis!r}")
    angle = np.deg2rad(float(tilt_deg))
    return np.cos(angle) * base + np.sin(angle) * other


def cut_plane_mask(
    tiles_per_axis: int, normal: str | Sequence[float] = "y", offset: float = 0.0
) -> np.ndarray:
    """(T^3,) bool mask, True = unknown: every tile whose centre is not on the given side n . x < ``offset``.

    Args:
        tiles_per_axis: T, tiles per axis of the model's grid.
        normal: the plane's normal (axis name or 3-vector; normalized here). The given side is the one it points
            away from.
        offset: the plane's signed distance from the origin along the unit normal, in cube units.
    """
    t = int(tiles_per_axis)
    if t < 1:
        raise MaskError(f"tiles_per_axis must be a positive integer, got {tiles_per_axis!r}")
    if not np.isfinite(offset):
        raise MaskError(f"the plane offset must be a finite number of cube units, got {offset!r}")
    centres = tile_bounds(t).mean(axis=1)  # (T^3, 3) in token order
    return ~(centres @ plane_normal(normal) < float(offset))
