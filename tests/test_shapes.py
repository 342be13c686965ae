"""The procedural shape generators: valid closed meshes, determinism, real variation, exact primitives."""

from __future__ import annotations

import collections

import numpy as np
import pytest
from manifold3d import CrossSection

from poclab.data.shapes import CATEGORIES, PAD, make_shape
from poclab.data.shapes.primitives import extrude_xz, revolve_profile, rod, round_corners, rounded_box
from poclab.errors import DatasetError


@pytest.fixture(scope="module")
def samples() -> dict[str, list]:
    """20 shapes per category (seeds 0..19)."""
    return {c: [make_shape(c, seed) for seed in range(20)] for c in CATEGORIES}


def test_at_least_eight_categories():
    assert len(CATEGORIES) >= 8
    assert {"chair", "table", "lamp", "vase", "mug", "airplane", "cabinet", "mechanical"} <= set(CATEGORIES)


@pytest.mark.parametrize("category", CATEGORIES)
def test_meshes_are_closed_oriented_and_normalized(samples, category):
    for mesh in samples[category][:6]:
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward orientation
        assert len(mesh.split(only_watertight=False)) == 1, "parts must fuse into one body"
        extent = mesh.bounds[1] - mesh.bounds[0]
        assert np.isclose(extent.max(), 2 - 2 * PAD)
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0, atol=1e-9)
        assert np.abs(mesh.vertices).max() <= 1 - PAD + 1e-9
        assert 100 < len(mesh.faces) < 12_000
        assert mesh.metadata["category"] == category


@pytest.mark.parametrize("category", CATEGORIES)
def test_same_seed_same_mesh_other_seed_other_shape(samples, category):
    again = make_shape(category, 3)
    np.testing.assert_array_equal(again.vertices, samples[category][3].vertices)
    np.testing.assert_array_equal(again.faces, samples[category][3].faces)
    # A Generator and a SeedSequence seed the same way as the int does.
    from_rng = make_shape(category, np.random.default_rng(3))
    np.testing.assert_array_equal(from_rng.vertices, again.vertices)
    volumes = [m.volume for m in samples[category][:5]]
    assert len(set(np.round(volumes, 6))) == 5


@pytest.mark.parametrize("category", CATEGORIES)
def test_real_variation_within_category(samples, category):
    meshes = samples[category]
    extents = np.array([m.bounds[1] - m.bounds[0] for m in meshes])
    log_aspect = np.log(extents / extents.max(axis=1, keepdims=True) + 1e-9)
    assert log_aspect.std(axis=0).max() > 0.08, "bounding-box proportions barely change"
    volumes = np.array([m.volume for m in meshes])
    assert volumes.std() / volumes.mean() > 0.15
    variants = collections.Counter(m.metadata["variant"] for m in meshes)
    assert len(variants) >= 2, variants


def test_unknown_category_is_a_clear_error():
    with pytest.raises(DatasetError, match="choose from chair"):
        make_shape("sofa", 0)


def test_rounded_box_volume_matches_the_analytic_rounded_box():
    a, b, c, r = 1.0, 0.6, 0.4, 0.1
    solid = rounded_box((0.3, -0.2, 0.1), (a, b, c), r)
    ia, ib, ic = a - 2 * r, b - 2 * r, c - 2 * r
    exact = ia * ib * ic + 2 * r * (ia * ib + ib * ic + ia * ic) + np.pi * r**2 * (ia + ib + ic) + 4 / 3 * np.pi * r**3
    assert solid.volume() == pytest.approx(exact, rel=0.03)
    assert solid.volume() < exact  # polygonal spheres sit inside the true ones
    lo, hi = np.array(solid.bounding_box()).reshape(2, 3)
    np.testing.assert_allclose(hi - lo, (a, b, c), atol=1e-6)


def test_revolved_tube_has_the_annulus_volume_in_either_winding():
    outer, inner, height, n = 0.5, 0.3, 0.8, 64
    profile = np.array([(inner, 0.0), (outer, 0.0), (outer, height), (inner, height)])
    polygon_factor = n * np.sin(2 * np.pi / n) / (2 * np.pi)  # area of the n-gon over the circle's
    exact = np.pi * (outer**2 - inner**2) * height * polygon_factor
    for points in (profile, profile[::-1]):
        solid = revolve_profile(points, segments=n)
        assert solid.volume() == pytest.approx(exact, rel=1e-6)
        lo, hi = np.array(solid.bounding_box()).reshape(2, 3)
        assert lo[1] == pytest.approx(0.0) and hi[1] == pytest.approx(height)  # the axis is +y


def test_concave_fillet_adds_the_circular_corner_area():
    radius = 0.1
    l_shape = CrossSection([np.array([(0, 0), (1, 0), (1, 0.3), (0.3, 0.3), (0.3, 1), (0, 1)])])
    filled = round_corners(l_shape, radius, convex=False)
    assert filled.area() - l_shape.area() == pytest.approx(radius**2 * (1 - np.pi / 4), rel=0.05)
    rounded = round_corners(l_shape, radius)  # also rounds the five convex corners
    assert rounded.area() - l_shape.area() == pytest.approx(radius**2 * (1 - np.pi / 4) * (1 - 5), rel=0.05)


def test_rod_runs_between_its_end_points():
    start, end, radius = np.array([0.1, -0.2, 0.3]), np.array([0.7, 0.5, -0.1]), 0.05
    solid = rod(start, end, radius, segments=48)
    length = np.linalg.norm(end - start)
    factor = 48 * np.sin(2 * np.pi / 48) / (2 * np.pi)
    assert solid.volume() == pytest.approx(np.pi * radius**2 * length * factor, rel=1e-6)
    vertices = np.asarray(solid.to_mesh64().vert_properties)[:, :3]
    axis = (end - start) / length
    along = (vertices - start) @ axis
    across = np.linalg.norm(vertices - start - along[:, None] * axis, axis=1)
    assert along.min() == pytest.approx(0, abs=1e-9) and along.max() == pytest.approx(length)
    assert across.max() == pytest.approx(radius)


def test_extrude_xz_stands_the_outline_on_the_floor():
    outline = CrossSection.square((0.4, 0.2))
    solid = extrude_xz(outline, 0.1, 0.35)
    assert solid.volume() == pytest.approx(0.4 * 0.2 * 0.25)
    lo, hi = np.array(solid.bounding_box()).reshape(2, 3)
    np.testing.assert_allclose([lo[1], hi[1]], [0.1, 0.35])
    np.testing.assert_allclose([hi[0] - lo[0], hi[2] - lo[2]], [0.4, 0.2])


# Face count and volume of seeds 0 and 1 of each category, as the manifold3d release of pyproject.toml builds them
# (3.5.4 and 3.5.5 agree; 3.0 triangulates differently and 4.0 also changes mug handles). The embedded data set and
# the shipped models' training shapes are these generators' output, so a library that builds other meshes must
# fail here rather than silently change the data.
REFERENCE_SHAPES = {
    "chair": (1840, 0.167904381, 552, 0.447033382),
    "table": (316, 0.817145744, 444, 0.287213211),
    "lamp": (668, 0.026999269, 1056, 0.008981315),
    "vase": (3840, 0.467714465, 3840, 0.626977760),
    "mug": (5058, 0.537211034, 5030, 0.565325650),
    "airplane": (1052, 0.061014518, 1420, 0.063165320),
    "cabinet": (636, 2.294117182, 332, 1.351800963),
    "mechanical": (2004, 0.434978159, 520, 0.442868152),
}


@pytest.mark.parametrize("category", CATEGORIES)
def test_generators_build_the_reference_meshes(samples, category):
    faces0, volume0, faces1, volume1 = REFERENCE_SHAPES[category]
    built = [(len(m.faces), m.volume) for m in samples[category][:2]]
    assert [f for f, _ in built] == [faces0, faces1], "another manifold3d release? pyproject.toml pins the one used"
    np.testing.assert_allclose([v for _, v in built], [volume0, volume1], rtol=1e-7)
