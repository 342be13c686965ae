"""Solid building blocks for the procedural shapes, as manifold3d solids in a +y-up frame.

Every helper returns a :class:`manifold3d.Manifold`: a closed, consistently oriented 2-manifold. Combining them with
``+`` (union) and ``-`` (difference) is an exact mesh boolean, so a shape made of overlapping parts is still one
watertight surface, which is what the winding-number SDF needs to be exact.

Coordinates are in the generator's own units (a shape is about one unit tall); :func:`to_trimesh` normalizes into the
cube at the end, so only proportions matter here. Up is +y, as in ShapeNet. manifold3d builds cylinders, extrusions
and revolutions along +z; the helpers turn them so callers never have to think about it.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import trimesh
from manifold3d import CrossSection, JoinType, Manifold, OpType

from poclab.geometry.grid import Normalization

# Segments around a full circle: enough for round parts to read as round at 64^3-128^3, few enough to keep a shape
# at a few thousand faces.
SEGMENTS = 32

# Rotation (3x4, no translation) taking manifold3d's +z construction axis to +y, keeping right-handedness.
_Z_TO_Y = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0]])


def union(parts: Sequence[Manifold]) -> Manifold:
    """Boolean union of all ``parts`` in one batched call (faster and more robust than folding ``+``)."""
    return Manifold.batch_boolean(list(parts), OpType.Add)


def difference(solid: Manifold, cutters: Sequence[Manifold]) -> Manifold:
    """``solid`` minus the union of ``cutters``."""
    if not cutters:
        return solid
    return Manifold.batch_boolean([solid, *cutters], OpType.Subtract)


def box(center: Sequence[float], size: Sequence[float]) -> Manifold:
    """Axis-aligned box with the given centre (x, y, z) and edge lengths (sx, sy, sz)."""
    return Manifold.cube(tuple(float(s) for s in size), center=True).translate(tuple(float(c) for c in center))


def rounded_box(center: Sequence[float], size: Sequence[float], radius: float) -> Manifold:
    """Box whose edges and corners are rounded with ``radius``: the convex hull of eight corner spheres.

    The radius is clipped to just under half the smallest edge so the result never degenerates.
    """
    size = np.asarray(size, dtype=float)
    r = float(min(radius, 0.49 * size.min()))
    if r <= 1e-6:
        return box(center, size)
    half = size / 2.0 - r
    sphere = Manifold.sphere(r, 12)
    corners = [sphere.translate(tuple(half * signs)) for signs in itertools.product((-1.0, 1.0), repeat=3)]
    return Manifold.batch_hull(corners).translate(tuple(float(c) for c in center))


def _frame_along(direction: np.ndarray) -> np.ndarray:
    """3x3 rotation whose third column is the unit vector ``direction`` (maps +z onto it)."""
    w = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, w)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(w, u), w], axis=1)


def rod(start: Sequence[float], end: Sequence[float], radius: float, end_radius: float | None = None,
        segments: int = 16) -> Manifold:
    """Cylinder (or truncated cone when ``end_radius`` is given) from point ``start`` to point ``end``."""
    p0, p1 = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    length = float(np.linalg.norm(p1 - p0))
    r1 = radius if end_radius is None else end_radius
    solid = Manifold.cylinder(length, float(radius), float(r1), segments)
    transform = np.concatenate([_frame_along(p1 - p0), p0[:, None]], axis=1)
    return solid.transform(transform)


def capsule(start: Sequence[float], end: Sequence[float], radius: float, segments: int = 16) -> Manifold:
    """A rod with hemispherical ends (the hull of two spheres): round, fillet-like joints for legs and struts."""
    sphere = Manifold.sphere(float(radius), segments)
    return Manifold.batch_hull([sphere.translate(tuple(map(float, start))), sphere.translate(tuple(map(float, end)))])


def vertical_cylinder(center_bottom: Sequence[float], height: float, radius: float, top_radius: float | None = None,
                      segments: int = SEGMENTS) -> Manifold:
    """Cylinder standing on ``center_bottom`` (x, y, z) and reaching ``height`` up along +y."""
    x, y, z = (float(c) for c in center_bottom)
    return rod((x, y, z), (x, y + height, z), radius, top_radius, segments)


def revolve_profile(profile: np.ndarray, segments: int = SEGMENTS, fillet: float = 0.0,
                    round_convex: bool = True) -> Manifold:
    """Solid of revolution about the +y axis of a closed 2-D profile.

    ``profile`` is (K, 2) points (r, y) with r >= 0 forming a simple polygon, in either winding order. ``fillet`` > 0
    fills its concave corners with circular fillets (where a hub meets a flange) and, with ``round_convex``, also
    rounds its convex edges. Rounding works on the profile mirrored across the axis, so corners that sit on the axis
    itself stay sharp and no dimple appears there.
    """
    points = np.asarray(profile, dtype=float)
    r, y = points[:, 0], points[:, 1]
    if np.dot(r, np.roll(y, -1)) - np.dot(np.roll(r, -1), y) < 0:  # shoelace: clockwise -> make it positive
        points = points[::-1]
    section = CrossSection([points])
    if fillet > 0:
        section = round_corners(section + section.mirror((1.0, 0.0)), fillet, convex=round_convex)
    # manifold3d keeps the part at r >= 0, revolves it about y and calls that axis z; turn it back to +y.
    return Manifold.revolve(section, segments).transform(_Z_TO_Y)


def round_corners(section: CrossSection, radius: float, convex: bool = True) -> CrossSection:
    """Round the corners of a 2-D outline: closing (+r, -r) fills concave corners, opening (-r, +r) rounds convex ones.

    Opening also removes any part thinner than 2r, so keep ``radius`` below half the thinnest wall.
    """
    # Pass the segment count: manifold3d's default circle quality gives a 3-gon for radii under about 0.5. It goes
    # by position (after the miter limit, 2.0 by default) because the keyword changed name in manifold3d 4.
    def offset(s: CrossSection, delta: float) -> CrossSection:
        return s.offset(delta, JoinType.Round, 2.0, SEGMENTS)

    section = offset(offset(section, radius), -radius)
    if convex:
        section = offset(offset(section, -radius), radius)
    return section


def extrude_xy(section: CrossSection, z0: float, z1: float) -> Manifold:
    """Extrude an outline drawn in the (x, y) plane through z from ``z0`` to ``z1`` (a plate facing +z)."""
    return Manifold.extrude(section, float(z1 - z0)).translate((0.0, 0.0, float(z0)))


def extrude_xz(section: CrossSection, y0: float, y1: float) -> Manifold:
    """Extrude an outline drawn in the (x, z) plane of the floor from height ``y0`` up to ``y1``."""
    # Extrusion runs along +z; the map (x, y, z) -> (x, z, y) is a reflection, so mirror z first to keep orientation.
    solid = Manifold.extrude(section, float(y1 - y0)).mirror((0.0, 0.0, 1.0))
    swap = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, float(y0)], [0.0, 1.0, 0.0, 0.0]])
    return solid.transform(swap)


def slab(corners: Sequence[Sequence[float]], thickness: float, segments: int = 8) -> Manifold:
    """A thin plate with round edges: the convex hull of spheres of diameter ``thickness`` at the ``corners``.

    Used for wings, tail planes and fins, whose outlines are convex polygons; the rounded leading edges come free.
    """
    sphere = Manifold.sphere(float(thickness) / 2.0, segments)
    return Manifold.batch_hull([sphere.translate(tuple(map(float, c))) for c in corners])


def to_trimesh(solid: Manifold, pad: float = 0.05) -> trimesh.Trimesh:
    """Convert to a trimesh normalized into the cube [-1 + pad, 1 - pad] with ``Normalization.fit``.

    Raises ``RuntimeError`` when manifold3d reports an invalid or empty result: that is a bug in a generator, not a
    user error.
    """
    if solid.is_empty() or solid.status().name != "NoError":
        raise RuntimeError(f"shape generator produced an invalid solid (status {solid.status().name})")
    mesh64 = solid.to_mesh64()
    vertices = np.asarray(mesh64.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh64.tri_verts, dtype=np.int64)
    vertices = Normalization.fit(vertices, pad=pad).apply(vertices)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
