"""Metrics against brute-force references (full distance matrices) and against shapes with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from conftest import sphere_at, sphere_sdf_grid
from poclab.errors import MeshError, PoclabError, ResolutionError, SDFError
from poclab.geometry.metrics import (
    METRIC_NAMES,
    MetricConfig,
    chamfer_l2,
    completeness,
    compute_metrics,
    f_score,
    hausdorff,
    inaccurate_normals,
    iou,
    normal_consistency,
    surface_metrics,
    unidirectional_hausdorff,
)
from poclab.geometry.surface_sampling import sample_surface

FAST = MetricConfig(points=20_000)
# Sampling biases HD up and F1 down by about the sample spacing (sqrt(area / points)); tests that read those
# against closed forms use enough points to keep that spacing well below the gaps and thresholds they test.
DENSE = MetricConfig(points=50_000)


# ---------------------------------------------------------------- slow, obvious references


def pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Euclidean distance matrix."""
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1))


def reference_metrics(pred, pred_n, gt, gt_n, diagonal, partial, f1_t=0.02, cmp_t=0.03, angle=5.0):
    dist = pairwise(pred, gt)
    p2g, g2p = dist.min(axis=1), dist.min(axis=0)
    nearest = dist.argmin(axis=1)
    precision, recall = np.mean(p2g < f1_t), np.mean(g2p < f1_t)
    cos = np.abs(np.sum(pred_n * gt_n[nearest], axis=1))
    angles = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    return {
        "precision": precision,
        "recall": recall,
        "f1": 2 * precision * recall / (precision + recall) if precision + recall else 0.0,
        "cmp": np.mean(g2p < cmp_t),
        "cd": 1000 * (np.mean(p2g**2) + np.mean(g2p**2)) / diagonal**2,
        "hd": max(p2g.max(), g2p.max()) / diagonal,
        "uhd": pairwise(partial, pred).min(axis=1).max() / diagonal,
        "nc": cos.mean(),
        "in": 100 * np.mean(angles > angle),
    }


def random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.fixture
def clouds():
    rng = np.random.default_rng(7)
    pred = rng.uniform(-1, 1, size=(300, 3))
    gt = pred[:250] + rng.normal(scale=0.02, size=(250, 3))  # close enough that thresholds split the points
    partial = rng.uniform(-1, 1, size=(40, 3))
    gt_n = random_unit(rng, 250)
    pred_n = np.concatenate([gt_n, random_unit(rng, 50)]) + rng.normal(scale=0.05, size=(300, 3))
    pred_n /= np.linalg.norm(pred_n, axis=1, keepdims=True)
    return pred, pred_n, gt, gt_n, partial


def test_surface_metrics_match_brute_force(clouds):
    pred, pred_n, gt, gt_n, partial = clouds
    got = surface_metrics(pred, pred_n, gt, gt_n, 1.7, partial, MetricConfig())
    want = reference_metrics(pred, pred_n, gt, gt_n, 1.7, partial)
    assert 0.05 < want["precision"] < 0.95 and 0.05 < want["in"] < 95  # the data exercise both sides
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def test_point_functions_match_brute_force(clouds):
    pred, pred_n, gt, gt_n, partial = clouds
    want = reference_metrics(pred, pred_n, gt, gt_n, 1.0, partial, f1_t=0.03, angle=10.0)
    assert chamfer_l2(pred, gt) == pytest.approx(want["cd"], rel=1e-9)
    assert hausdorff(pred, gt) == pytest.approx(want["hd"], rel=1e-9)
    assert unidirectional_hausdorff(partial, pred) == pytest.approx(want["uhd"], rel=1e-9)
    assert f_score(pred, gt, 0.03) == pytest.approx((want["precision"], want["recall"], want["f1"]), rel=1e-9)
    assert completeness(pred, gt, 0.03) == pytest.approx(want["cmp"], rel=1e-9)
    assert normal_consistency(pred, pred_n, gt, gt_n) == pytest.approx(want["nc"], rel=1e-9)
    assert inaccurate_normals(pred, pred_n, gt, gt_n, angle_deg=10.0) == pytest.approx(want["in"], rel=1e-9)


def test_chamfer_is_squared_not_unsquared():
    # Every nearest distance is 0.1: CD-L2 = 1000 * (0.01 + 0.01); an unsquared chamfer would give 1000 * 0.2.
    a = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    assert chamfer_l2(a, a + [0.1, 0, 0]) == pytest.approx(20.0)
    assert hausdorff(a, a + [0.1, 0, 0]) == pytest.approx(0.1)


# ---------------------------------------------------------------- analytic shapes


@pytest.mark.parametrize("r_pred, r_gt", [(0.5, 0.6), (0.7, 0.6)])
def test_concentric_spheres_closed_form(r_pred, r_gt):
    m = compute_metrics(sphere_at(r_pred), sphere_at(r_gt), config=DENSE)
    gap, diagonal = abs(r_gt - r_pred), 2 * r_gt * math.sqrt(3)
    # Every nearest distance is the gap (plus a sample spacing sideways, which only HD, a maximum, feels).
    assert 0.995 * gap / diagonal < m["hd"] < 1.04 * gap / diagonal
    assert m["cd"] == pytest.approx(1000 * 2 * gap**2 / diagonal**2, rel=0.01)
    assert m["f1"] == 0.0 and m["cmp"] == 0.0  # gap 0.1 > both thresholds (0.02, 0.03)
    assert m["nc"] > 0.999 and m["in"] == 0.0
    assert m["iou"] is None and m["uhd"] is None


def test_spheres_closer_than_threshold_score_one():
    m = compute_metrics(sphere_at(0.6), sphere_at(0.605), config=DENSE)
    assert m["f1"] > 0.999 and m["cmp"] > 0.999


def test_mesh_against_itself():
    mesh = sphere_at(0.5)
    m = compute_metrics(mesh, mesh, partial_mesh=mesh, config=DENSE)
    assert m["f1"] == 1.0 and m["cmp"] == 1.0
    assert m["cd"] < 0.05 and m["hd"] < 0.02 and m["uhd"] < 0.02
    assert m["nc"] > 0.999 and m["in"] == 0.0


def test_default_point_count_measures_the_shape_not_the_sampling():
    """A shape against itself, sampled independently, must score F1 ~1 at the default count: at too few points the
    nearest-sample spacing sqrt(area / points) nears the 0.02 threshold and F1 drops for a perfect prediction."""
    mesh = sphere_at(0.9)  # area 10.2, about the largest surface of a normalized shape
    assert compute_metrics(mesh, mesh)["f1"] > 0.999
    sparse = compute_metrics(mesh, mesh, config=MetricConfig(points=10_000))["f1"]
    assert sparse < 0.9  # the bias the default avoids, so the first check could fail


def test_partial_far_from_completion_gives_its_distance():
    # A partial input 0.3 to the side of a sphere of radius 0.5: its far side is 0.3 from the completion.
    gt = sphere_at(0.5)
    partial = sphere_at(0.5, center=(0.3, 0, 0))
    m = compute_metrics(gt, gt, partial_mesh=partial, config=FAST)
    assert m["uhd"] == pytest.approx(0.3 / math.sqrt(3), rel=0.03)


def test_scales_cd_hd_by_ground_truth_diagonal():
    small = compute_metrics(sphere_at(0.25), sphere_at(0.3), config=FAST)
    large = compute_metrics(sphere_at(0.5), sphere_at(0.6), config=FAST)
    assert large["cd"] == pytest.approx(small["cd"], rel=1e-6)
    assert large["hd"] == pytest.approx(small["hd"], rel=1e-6)


def rotated_cube(degrees: float) -> trimesh.Trimesh:
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cube.apply_transform(trimesh.transformations.rotation_matrix(math.radians(degrees), [0, 1, 0]))
    return cube


def exact_normal_metrics(pred: trimesh.Trimesh, gt: trimesh.Trimesh, n: int = 4000) -> tuple[float, float]:
    """NC and IN with the exact nearest surface point (trimesh's closest point), not the nearest sample."""
    points, normals = sample_surface(pred, n, seed=3)
    _, _, triangle = trimesh.proximity.closest_point(gt, points)
    cos = np.abs(np.sum(normals * gt.face_normals[triangle], axis=1))
    return float(cos.mean()), 100.0 * float(np.mean(np.degrees(np.arccos(np.clip(cos, 0, 1))) > 5.0))


@pytest.mark.parametrize("degrees", [3.0, 10.0, 45.0])
def test_rotated_cube_normals_match_exact_nearest_surface(degrees):
    pred, gt = rotated_cube(degrees), rotated_cube(0.0)
    m = compute_metrics(pred, gt, config=MetricConfig(points=50_000))
    exact_nc, exact_in = exact_normal_metrics(pred, gt)
    assert m["nc"] == pytest.approx(exact_nc, abs=0.02)
    assert m["in"] == pytest.approx(exact_in, abs=3.0)
    if degrees == 45.0:
        # Side faces meet the ground truth's at 45 degrees (|cos| = 0.707): far from consistent.
        assert m["nc"] < 0.9 and m["in"] > 50.0


# ---------------------------------------------------------------- IoU


def lens_volume(r1: float, r2: float, d: float) -> float:
    """Volume of the intersection of two balls of radii r1, r2 whose centres are d apart (|r1 - r2| < d < r1 + r2)."""
    return math.pi * (r1 + r2 - d) ** 2 * (d**2 + 2 * d * r2 - 3 * r2**2 + 2 * d * r1 + 6 * r2 * r1 - 3 * r1**2) / (12 * d)


def test_iou_concentric_spheres_volume_ratio():
    assert iou(sphere_sdf_grid(64, 0.4), sphere_sdf_grid(64, 0.6)) == pytest.approx((0.4 / 0.6) ** 3, abs=0.01)


def test_iou_offset_spheres_lens_formula():
    r1, r2, d = 0.5, 0.4, 0.3
    inter = lens_volume(r1, r2, d)
    union = 4 / 3 * math.pi * (r1**3 + r2**3) - inter
    got = iou(sphere_sdf_grid(64, r1), sphere_sdf_grid(64, r2, center=(d, 0, 0)))
    assert got == pytest.approx(inter / union, abs=0.01)


def test_iou_edge_cases():
    a = sphere_sdf_grid(16, 0.5)
    assert iou(a, a) == 1.0
    assert iou(sphere_sdf_grid(16, 0.3, (-0.5, 0, 0)), sphere_sdf_grid(16, 0.3, (0.5, 0, 0))) == 0.0
    outside = np.ones((16, 16, 16))
    assert iou(outside, outside) == 1.0
    assert iou(outside, a) == 0.0


def test_iou_rejects_bad_grids():
    with pytest.raises(ResolutionError, match="same shape"):
        iou(np.ones((8, 8, 8)), np.ones((16, 16, 16)))
    with pytest.raises(ResolutionError):
        iou(np.ones((8, 8)), np.ones((8, 8)))
    bad = np.ones((8, 8, 8))
    bad[0, 0, 0] = np.nan
    with pytest.raises(SDFError, match="NaN"):
        iou(bad, np.ones((8, 8, 8)))


def test_compute_metrics_reports_iou_from_grids():
    m = compute_metrics(sphere_at(0.4), sphere_at(0.6), pred_sdf=sphere_sdf_grid(32, 0.4),
                        gt_sdf=sphere_sdf_grid(32, 0.6), config=FAST)
    assert m["iou"] == pytest.approx((0.4 / 0.6) ** 3, abs=0.03)
    with pytest.raises(SDFError, match="both"):
        compute_metrics(sphere_at(0.4), sphere_at(0.6), pred_sdf=sphere_sdf_grid(32, 0.4), config=FAST)


# ---------------------------------------------------------------- seeds, empty meshes, bad input


def test_same_seed_same_metrics_other_seed_differs():
    pred, gt = sphere_at(0.5), rotated_cube(20.0)
    first = compute_metrics(pred, gt, partial_mesh=pred, config=MetricConfig(points=5000, seed=4))
    again = compute_metrics(pred, gt, partial_mesh=pred, config=MetricConfig(points=5000, seed=4))
    other = compute_metrics(pred, gt, partial_mesh=pred, config=MetricConfig(points=5000, seed=5))
    assert first == again
    assert first["cd"] != other["cd"]
    assert set(first) == set(METRIC_NAMES)


def test_empty_prediction_gets_worst_values():
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    m = compute_metrics(empty, sphere_at(0.5), partial_mesh=sphere_at(0.5), config=FAST)
    assert (m["f1"], m["precision"], m["recall"], m["cmp"], m["nc"], m["in"]) == (0, 0, 0, 0, 0, 100)
    assert math.isinf(m["cd"]) and math.isinf(m["hd"]) and math.isinf(m["uhd"])


def test_empty_ground_truth_is_an_error():
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(MeshError, match="ground-truth"):
        compute_metrics(sphere_at(0.5), empty, config=FAST)
    with pytest.raises(MeshError, match="prediction"):
        compute_metrics("pred.obj", sphere_at(0.5), config=FAST)


def test_empty_partial_constrains_nothing():
    degenerate = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=[[0, 1, 2]])  # one zero-area face
    assert compute_metrics(sphere_at(0.5), sphere_at(0.5), partial_mesh=degenerate, config=FAST)["uhd"] == 0.0


def test_config_thresholds_and_validation():
    assert (MetricConfig().f1_threshold, MetricConfig().cmp_threshold) == pytest.approx((0.02, 0.03))
    assert MetricConfig(side=1.0).f1_threshold == pytest.approx(0.01)
    for bad in ({"points": 0}, {"points": 2.5}, {"side": -1.0}, {"f1_fraction": 0.0}, {"normal_angle_deg": 95}):
        with pytest.raises(PoclabError):
            MetricConfig(**bad)


# ---------------------------------------------------------------- surface sampling


def test_samples_lie_on_faces_with_their_normals():
    points, normals = sample_surface(rotated_cube(0.0), 5000, seed=1)
    # On a unit cube each point sits on the face its normal names: the coordinate along the normal is +-0.5.
    along = np.sum(points * normals, axis=1)
    np.testing.assert_allclose(along, 0.5, atol=1e-12)
    assert np.abs(points).max() <= 0.5 + 1e-12
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)


def test_sampling_is_area_weighted_and_seeded():
    # Two triangles with areas 1/2 and 3/2: a quarter of the points belong on the first.
    mesh = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [3, 0, 5], [0, 1, 5]],
                           faces=[[0, 1, 2], [3, 4, 5]])
    points, _ = sample_surface(mesh, 40_000, seed=2)
    on_first = points[:, 2] < 1
    assert on_first.mean() == pytest.approx(0.25, abs=0.01)  # binomial sd 0.002
    np.testing.assert_allclose(points[on_first].mean(axis=0), [1 / 3, 1 / 3, 0], atol=0.01)  # uniform inside
    again, _ = sample_surface(mesh, 40_000, seed=2)
    np.testing.assert_array_equal(points, again)


def test_sampling_rejects_bad_input():
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(MeshError, match="no surface"):
        sample_surface(empty, 10)
    with pytest.raises(MeshError, match="positive integer"):
        sample_surface(sphere_at(1.0), 0)
