"""SDFs: exact distances against a brute-force reference, signs against the exact winding number, analytic shapes."""

from __future__ import annotations

import igl
import numpy as np
import pytest
import trimesh

from conftest import SPHERE_RADIUS, box_sdf
from poclab.errors import MeshError, ResolutionError, SDFError
from poclab.geometry.grid import Normalization, grid_points, voxel_size
from poclab.geometry import sdf as sdf_module
from poclab.geometry.sdf import DISTANCE_BACKENDS, MeshDistance, load_sdf_npz, mesh_to_sdf, save_sdf_npz, sdf_at_points


def _segment_distance(p, a, b):
    """(P, T) distance from points p (P, 3) to segments a-b (T, 3)."""
    ab = b - a
    t = np.einsum("ptk,tk->pt", p[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-300)
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - closest, axis=2)


def brute_force_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Slow obvious reference: for every point and every triangle, the distance to the plane if the projection
    falls inside the triangle, else the distance to the nearest edge; then the minimum over triangles."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = points[:, None] - a[None]
    height = np.einsum("ptk,tk->pt", offset, normal)
    projected = points[:, None] - height[..., None] * normal[None]
    inside = np.ones(height.shape, dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):  # same side of every edge as the triangle's normal
        inside &= np.einsum("ptk,tk->pt", np.cross((v - u)[None], projected - u[None]), normal) >= 0
    edges = np.minimum(np.minimum(_segment_distance(points, a, b), _segment_distance(points, b, c)),
                       _segment_distance(points, c, a))
    return np.where(inside, np.abs(height), edges).min(axis=1)


def sign_mismatch_fraction(mesh: trimesh.Trimesh, n: int, sdf: np.ndarray) -> float:
    """Fraction of grid points farther than one voxel from the surface whose sign disagrees with the exact
    generalized winding number (igl.winding_number, a direct solid-angle sum)."""
    points = grid_points(n)
    exact_inside = igl.winding_number(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), points) > 0.5
    far = np.abs(sdf.ravel()) > voxel_size(n)
    return float(((sdf.ravel() < 0) != exact_inside)[far].mean())


SMALL_MESHES = {
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=1, radius=0.7),
    "box": lambda: trimesh.creation.box(extents=(1.2, 0.8, 1.0)),
    "torus": lambda: trimesh.creation.torus(major_radius=0.55, minor_radius=0.25, major_sections=12, minor_sections=8),
}


INSTALLED_BACKENDS = [b for b in DISTANCE_BACKENDS if b != "fcpw" or sdf_module.fcpw is not None]


@pytest.mark.parametrize("backend", INSTALLED_BACKENDS)
@pytest.mark.parametrize("shape", sorted(SMALL_MESHES))
def test_distances_match_brute_force(shape, backend):
    mesh = SMALL_MESHES[shape]()
    rng = np.random.default_rng(0)
    points = np.concatenate([grid_points(10), rng.uniform(-1.2, 1.2, (300, 3)),
                             mesh.sample(200, seed=1) + rng.normal(0, 0.01, (200, 3))])
    expected = brute_force_distance(points, mesh)
    np.testing.assert_allclose(MeshDistance(mesh, backend).unsigned(points), expected, atol=1e-6)
    grid = mesh_to_sdf(mesh, 16)
    np.testing.assert_allclose(np.abs(grid).ravel(), brute_force_distance(grid_points(16), mesh), atol=1e-4)


@pytest.mark.parametrize("backend", INSTALLED_BACKENDS)
def test_distances_far_from_the_origin_stay_exact(backend):
    """fcpw computes in float32: the shift to the mesh's centre keeps a mesh at x = 1000 as exact as one at 0."""
    mesh = SMALL_MESHES["torus"]()
    mesh.apply_translation((1000.0, -250.0, 40.0))
    points = np.random.default_rng(1).uniform(-1.2, 1.2, (700, 3)) + mesh.bounds.mean(axis=0)
    np.testing.assert_allclose(MeshDistance(mesh, backend).unsigned(points), brute_force_distance(points, mesh),
                               atol=1e-5)


def test_query_order_is_a_permutation_spread_over_threads():
    points = np.random.default_rng(2).uniform(-1, 1, (5000, 3))
    order = sdf_module._coherent_order(points)
    assert np.array_equal(np.sort(order), np.arange(len(points)))
    # every half of the reordered points spans the whole cube (each thread gets a like share of far points)
    for half in np.array_split(points[order], 2):
        assert (half.min(axis=0) < -0.95).all() and (half.max(axis=0) > 0.95).all()


def test_unknown_or_missing_backend_is_a_clear_error(monkeypatch):
    with pytest.raises(SDFError, match="unknown distance backend"):
        MeshDistance(SMALL_MESHES["box"](), backend="embree")
    monkeypatch.setattr(sdf_module, "fcpw", None)
    with pytest.raises(SDFError, match="pip install fcpw"):
        MeshDistance(SMALL_MESHES["box"](), backend="fcpw")
    assert MeshDistance(SMALL_MESHES["box"]()).backend == "libigl"  # the fallback where fcpw has no wheel


@pytest.mark.parametrize("shape", ["sphere_mesh", "box_mesh", "torus_mesh", "hollow_sphere_mesh"])
def test_winding_sign_agrees_with_exact_winding_number(shape, request):
    mesh = request.getfixturevalue(shape)
    n = 48
    assert sign_mismatch_fraction(mesh, n, mesh_to_sdf(mesh, n)) < 0.0005


def test_sparse_sign_equals_winding_at_every_point(hollow_sphere_mesh, torus_mesh):
    for mesh in (hollow_sphere_mesh, torus_mesh):
        distance = MeshDistance(mesh)
        assert distance.watertight
        n = 40
        dense_inside = distance.winding(grid_points(n)) > 0.5
        np.testing.assert_array_equal(mesh_to_sdf(distance, n).ravel() < 0, dense_inside)
    # The cavity of the hollow sphere is outside the solid.
    assert mesh_to_sdf(hollow_sphere_mesh, 40)[20, 20, 20] > 0


def test_sphere_matches_analytic_sdf():
    r = SPHERE_RADIUS
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=r)
    points = grid_points(32)
    analytic = np.linalg.norm(points, axis=1) - r
    # The polyhedron lies inside the true sphere, at most the sagitta of an edge away (about 1e-3 here).
    np.testing.assert_allclose(mesh_to_sdf(mesh, 32).ravel(), analytic, atol=1.5e-3)


def test_box_matches_analytic_sdf(box_mesh):
    points = grid_points(32)
    np.testing.assert_allclose(mesh_to_sdf(box_mesh, 32).ravel(), box_sdf(points), atol=1e-5)


@pytest.mark.parametrize("shape", ["box_mesh", "torus_mesh", "hollow_sphere_mesh"])
def test_a_closed_mesh_with_inverted_faces_has_the_same_sdf(shape, request):
    mesh = request.getfixturevalue(shape)
    inverted = mesh.copy()
    inverted.invert()  # every face points inward: the winding number is -1 where it was 1
    assert inverted.is_watertight and inverted.volume < 0 and MeshDistance(inverted).watertight
    # the sparse sign of watertight meshes, and the dense one (MeshDistance.signed, as for open meshes); the
    # magnitudes may differ in the last float32 bit (fcpw visits the reversed triangles' vertices in another order)
    points = np.random.default_rng(0).uniform(-1, 1, (2000, 3))
    for got, want in ((mesh_to_sdf(inverted, 32), mesh_to_sdf(mesh, 32)),
                      (MeshDistance(inverted).signed(points), MeshDistance(mesh).signed(points))):
        np.testing.assert_array_equal(got < 0, want < 0)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_an_inverted_box_matches_the_analytic_sdf(box_mesh):
    box_mesh.invert()
    np.testing.assert_allclose(mesh_to_sdf(box_mesh, 32).ravel(), box_sdf(grid_points(32)), atol=1e-5)


def test_sdf_at_points_matches_grid_and_reuses_trees(torus_mesh):
    distance = MeshDistance(torus_mesh)
    points = grid_points(16)
    values = sdf_at_points(distance, points)
    assert values.dtype == np.float32
    np.testing.assert_array_equal(values, sdf_at_points(torus_mesh, points))
    np.testing.assert_allclose(values.reshape(16, 16, 16), mesh_to_sdf(torus_mesh, 16), atol=1e-7)


def test_shell_sign_on_closed_sphere_is_dilated_by_h(sphere_mesh):
    n = 32
    h = voxel_size(n)
    shell = mesh_to_sdf(sphere_mesh, n, sign="shell")
    exact = mesh_to_sdf(sphere_mesh, n)
    outside = exact > h
    np.testing.assert_allclose(shell[outside], exact[outside] - h, atol=1e-6)
    assert (shell[exact <= h] <= 0).all()  # the shell and the interior are filled
    assert (shell[exact < -h] < -h).all()  # deep inside stays well inside


def test_shell_sign_fills_an_open_sheet():
    # A square sheet with no inside: the winding sign leaves it empty-ish, the shell makes a slab of width 2h.
    sheet = trimesh.Trimesh([[-0.6, 0, -0.6], [0.6, 0, -0.6], [0.6, 0, 0.6], [-0.6, 0, 0.6]], [[0, 1, 2], [0, 2, 3]])
    n = 32
    h = voxel_size(n)
    shell = mesh_to_sdf(sheet, n, sign="shell")
    unsigned = MeshDistance(sheet).unsigned(grid_points(n)).reshape(n, n, n)
    np.testing.assert_array_equal(shell < 0, unsigned < h)
    np.testing.assert_allclose(shell[unsigned > h], unsigned[unsigned > h] - h, atol=1e-6)
    with pytest.raises(SDFError, match="shell width"):
        mesh_to_sdf(sheet, n, sign="shell", shell_width=0.0)


def test_bad_inputs_raise_clear_errors(sphere_mesh):
    with pytest.raises(ResolutionError):
        mesh_to_sdf(sphere_mesh, 0)
    with pytest.raises(ResolutionError):
        mesh_to_sdf(sphere_mesh, 12.5)
    with pytest.raises(SDFError, match="unknown sign method 'parity'"):
        mesh_to_sdf(sphere_mesh, 16, sign="parity")
    broken = sphere_mesh.copy()
    broken.vertices[0] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        mesh_to_sdf(broken, 16)
    with pytest.raises(SDFError, match=r"shape \(M, 3\)"):
        sdf_at_points(sphere_mesh, np.zeros((4, 2)))
    with pytest.raises(SDFError, match="NaN"):
        sdf_at_points(sphere_mesh, np.full((1, 3), np.nan))


def test_npz_round_trip(tmp_path, sphere_mesh):
    grid = mesh_to_sdf(sphere_mesh, 16)
    normalization = Normalization(center=(1.0, 2.0, 3.0), scale=0.5)
    path = save_sdf_npz(tmp_path / "s.npz", grid, normalization, sign="winding")
    loaded, loaded_normalization = load_sdf_npz(path)
    np.testing.assert_array_equal(loaded, grid)
    assert loaded_normalization == normalization
    assert load_sdf_npz(save_sdf_npz(tmp_path / "c.npz", grid))[1] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz", "s.npz"]


@pytest.mark.parametrize(
    "arrays, expected",
    [
        ({"grid": np.zeros((4, 4, 4))}, "no 'sdf' array"),
        ({"sdf": np.zeros((4, 4, 5))}, "cubic"),
        ({"sdf": np.full((4, 4, 4), np.nan)}, "NaN"),
        ({"sdf": np.zeros((4, 4, 4), dtype=np.int32)}, "floating"),
        ({"sdf": np.zeros((4, 4, 4)), "resolution": 8}, "does not match"),
        ({"sdf": np.zeros((4, 4, 4)), "center": np.zeros(3)}, "only one of"),
        ({"sdf": np.zeros((4, 4, 4)), "center": np.zeros(3), "scale": -1.0}, "positive"),
    ],
)
def test_malformed_npz_raises_sdf_error(tmp_path, arrays, expected):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(SDFError, match=expected):
        load_sdf_npz(path)


def test_unreadable_or_missing_npz(tmp_path):
    path = tmp_path / "text.npz"
    path.write_text("not a zip")
    with pytest.raises(SDFError, match="not a readable"):
        load_sdf_npz(path)
    with pytest.raises(SDFError, match="no such SDF file"):
        load_sdf_npz(tmp_path / "absent.npz")
