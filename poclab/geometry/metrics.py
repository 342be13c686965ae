"""Completion metrics of the paper (appendix B, ``docs/metrics.md``): IoU, F1, CD, HD, UHD, NC, IN and CMP.

Every surface metric is estimated on points sampled uniformly on the meshes (:mod:`poclab.geometry.surface_sampling`)
with nearest neighbours from :class:`scipy.spatial.cKDTree`. Two scales are in play, as in the paper:

- **CD, HD, UHD** are reported at the scale where the ground-truth bounding-box diagonal is 1: distances are divided
  by that diagonal (CD, a mean of squared distances, by its square). CD is the L2 Chamfer distance (squared
  distances, not the unsquared sum some libraries call "chamfer") multiplied by 1000.
- **F1, precision, recall, CMP** use thresholds in the units of the normalized cube [-1, 1]^3 (side 2), not the
  diagonal-1 scale: F1 counts neighbours closer than 1% of the cube side (0.02), CMP is the recall at 1.5% (0.03).
- **NC, IN** compare face normals of each predicted point x and its nearest ground-truth point y, following the
  paper's one-way definition (prediction -> ground truth): NC is the mean of ``|n_x . n_y|`` (orientation-free, so
  flipped normals do not count), IN the percentage (0-100) of points where ``arccos |n_x . n_y|`` exceeds 5 degrees.
- **IoU** compares the inside sets (sdf < 0) of two SDF grids of the same shape.

The point-level functions below take points in whatever units they are given; :func:`compute_metrics` applies the
scales above and expects meshes already in the normalized cube frame.

Empty predictions (marching cubes found no zero crossing) get defined worst values instead of an error, so one bad
shape does not abort an evaluation over a data set: precision, recall, F1 and CMP are 0, CD, HD and UHD are
``inf``, NC is 0 and IN is 100. An empty ground truth raises :class:`MeshError` (there is nothing to compare with).
An empty partial input constrains nothing, so its UHD is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from poclab.errors import MeshError, PoclabError, ResolutionError, SDFError
from poclab.geometry.surface_sampling import DEFAULT_POINTS, is_empty_surface, sample_surface

METRIC_NAMES = ("iou", "f1", "precision", "recall", "cd", "hd", "uhd", "nc", "in", "cmp")


@dataclass(frozen=True)
class MetricConfig:
    """Settings of :func:`compute_metrics`.

    Sampling biases HD up and F1/CMP down by about the sample spacing ``sqrt(area / points)``; keep it well below
    the thresholds (100k points on a normalized shape's surface of area 4-10 give 0.006-0.01, under 0.02).

    Attributes:
        points: surface samples per mesh (paper: 1M; 100k by default for speed).
        seed: seed of the surface sampling; the same seed gives the same metrics.
        f1_fraction: F1 threshold as a fraction of the volume's side length (paper: 1%).
        cmp_fraction: CMP threshold as a fraction of the side length (paper: 1.5%).
        normal_angle_deg: IN counts normals more than this many degrees off their neighbour's.
        side: side length of the volume the meshes live in, in cube units (2 for [-1, 1]^3).
    """

    points: int = DEFAULT_POINTS
    seed: int = 0
    f1_fraction: float = 0.01
    cmp_fraction: float = 0.015
    normal_angle_deg: float = 5.0
    side: float = 2.0

    def __post_init__(self) -> None:
        if isinstance(self.points, bool) or not isinstance(self.points, (int, np.integer)) or self.points <= 0:
            raise PoclabError(f"the number of surface points (--points) must be a positive integer, "
                              f"got {self.points!r}")
        for name in ("f1_fraction", "cmp_fraction", "side"):
            if not getattr(self, name) > 0:
                raise PoclabError(f"MetricConfig.{name} must be positive, got {getattr(self, name)!r}")
        if not 0 <= self.normal_angle_deg < 90:
            raise PoclabError(f"MetricConfig.normal_angle_deg must be in [0, 90), got {self.normal_angle_deg!r}")

    @property
    def f1_threshold(self) -> float:
        """F1 distance threshold in cube units (0.02 for the default cube of side 2)."""
        return self.f1_fraction * self.side

    @property
    def cmp_threshold(self) -> float:
        """CMP distance threshold in cube units (0.03 for the default cube of side 2)."""
        return self.cmp_fraction * self.side


def nearest_neighbors(queries: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each of the (Q, 3) ``queries``, the distance to and index of its nearest of the (R, 3) ``reference``."""
    distances, indices = _tree(reference).query(queries, k=1, workers=-1)
    return distances, indices


def _tree(points: np.ndarray) -> cKDTree:
    # Queries far from the sampled surface (a poor completion) visit many nodes; keeping the split rectangles
    # (compact_nodes=False) instead of shrinking them to the points makes such queries several times faster, at no
    # cost near the surface (docs/performance.md).
    return cKDTree(points, compact_nodes=False)


def chamfer_l2(pred_points: np.ndarray, gt_points: np.ndarray) -> float:
    """L2 Chamfer x 1000 (paper Eq. 5): mean squared nearest distance pred->gt plus gt->pred, in (input units)^2."""
    d_pred_to_gt, _ = nearest_neighbors(pred_points, gt_points)
    d_gt_to_pred, _ = nearest_neighbors(gt_points, pred_points)
    return _chamfer(d_pred_to_gt, d_gt_to_pred)


def hausdorff(pred_points: np.ndarray, gt_points: np.ndarray) -> float:
    """Symmetric Hausdorff distance (paper Eq. 3): the largest nearest distance either way, in input units."""
    d_pred_to_gt, _ = nearest_neighbors(pred_points, gt_points)
    d_gt_to_pred, _ = nearest_neighbors(gt_points, pred_points)
    return max(float(d_pred_to_gt.max()), float(d_gt_to_pred.max()))


def unidirectional_hausdorff(partial_points: np.ndarray, pred_points: np.ndarray) -> float:
    """UHD (fidelity, paper Eq. 4): the largest distance from a partial-input point to the completion, input units."""
    if len(partial_points) == 0:
        return 0.0
    return float(nearest_neighbors(partial_points, pred_points)[0].max())


def f_score(pred_points: np.ndarray, gt_points: np.ndarray, threshold: float) -> tuple[float, float, float]:
    """``(precision, recall, f1)`` at ``threshold`` (input units).

    Precision is the fraction of predicted points with a ground-truth point closer than ``threshold``, recall the
    fraction of ground-truth points with a predicted point that close; F1 is their harmonic mean (0 if both are 0).
    """
    d_pred_to_gt, _ = nearest_neighbors(pred_points, gt_points)
    d_gt_to_pred, _ = nearest_neighbors(gt_points, pred_points)
    return _f_score(d_pred_to_gt, d_gt_to_pred, threshold)


def completeness(pred_points: np.ndarray, gt_points: np.ndarray, threshold: float) -> float:
    """CMP: the fraction of ground-truth points with a predicted point closer than ``threshold`` (input units)."""
    return float(np.mean(nearest_neighbors(gt_points, pred_points)[0] < threshold))


def normal_consistency(
    pred_points: np.ndarray, pred_normals: np.ndarray, gt_points: np.ndarray, gt_normals: np.ndarray
) -> float:
    """NC (paper Eq. 6): mean ``|n_x . n_y|`` over predicted points x, y the nearest ground-truth point (1 = agree)."""
    _, nearest = nearest_neighbors(pred_points, gt_points)
    return float(np.mean(_abs_cosines(pred_normals, gt_normals[nearest])))


def inaccurate_normals(
    pred_points: np.ndarray,
    pred_normals: np.ndarray,
    gt_points: np.ndarray,
    gt_normals: np.ndarray,
    angle_deg: float = 5.0,
) -> float:
    """IN: percentage (0-100) of predicted points whose normal is more than ``angle_deg`` off its neighbour's.

    The angle is ``arccos |n_x . n_y|`` (in [0, 90] degrees), with y the nearest ground-truth point, as for NC.
    """
    _, nearest = nearest_neighbors(pred_points, gt_points)
    return _inaccurate_percent(_abs_cosines(pred_normals, gt_normals[nearest]), angle_deg)


def iou(sdf_a: np.ndarray, sdf_b: np.ndarray) -> float:
    """Intersection over union of the inside sets (sdf < 0) of two SDF grids of the same (N, N, N) shape.

    Two grids that are both entirely outside describe the same (empty) shape: their IoU is 1.

    Raises:
        ResolutionError: if the grids are not 3-D or differ in shape.
        SDFError: if a grid holds NaN.
    """
    a, b = np.asarray(sdf_a), np.asarray(sdf_b)
    if a.ndim != 3 or a.shape != b.shape:
        raise ResolutionError(
            f"IoU needs two 3-D SDF grids of the same shape, got {a.shape} and {b.shape}; "
            "sample both shapes at the same resolution"
        )
    if np.isnan(a).any() or np.isnan(b).any():
        raise SDFError("an SDF grid holds NaN values; recompute it from a valid mesh")
    inside_a, inside_b = a < 0, b < 0
    union = np.count_nonzero(inside_a | inside_b)
    if union == 0:
        return 1.0
    return np.count_nonzero(inside_a & inside_b) / union


def require_reference_surface(gt_mesh: trimesh.Trimesh) -> None:
    """Raise :class:`MeshError` when the ground truth has no surface: no metric has anything to compare with."""
    if is_empty_surface(gt_mesh):
        raise MeshError("the ground-truth mesh has no surface (no faces of positive area); metrics need a reference")


def compute_metrics(
    pred_mesh: trimesh.Trimesh,
    gt_mesh: trimesh.Trimesh,
    partial_mesh: trimesh.Trimesh | None = None,
    pred_sdf: np.ndarray | None = None,
    gt_sdf: np.ndarray | None = None,
    config: MetricConfig = MetricConfig(),
) -> dict[str, float | None]:
    """Every metric of the paper for one completed shape.

    Args:
        pred_mesh, gt_mesh: the completion and the ground truth, both in the normalized cube frame (cube units).
        partial_mesh: the given partial input in the same frame; without it UHD is None.
        pred_sdf, gt_sdf: (N, N, N) SDF grids for IoU; give both or neither (IoU is None without them).
        config: number of samples, seed and thresholds.

    Returns:
        A dict with the keys of :data:`METRIC_NAMES`: ``iou``, ``f1``, ``precision``, ``recall`` and ``cmp`` in
        [0, 1]; ``cd`` (x 1000), ``hd`` and ``uhd`` at the scale where the ground-truth bounding-box diagonal is 1;
        ``nc`` in [0, 1]; ``in`` in percent. See the module docstring for empty meshes.

    Raises:
        MeshError: if the ground truth has no surface.
        PoclabError: if only one of the two SDF grids is given (and the errors of :func:`iou`).
    """
    if (pred_sdf is None) != (gt_sdf is None):
        raise SDFError("IoU needs both SDF grids; pass pred_sdf and gt_sdf together, or neither")
    for role, mesh in (("prediction", pred_mesh), ("ground truth", gt_mesh), ("partial input", partial_mesh)):
        if not isinstance(mesh, trimesh.Trimesh) and not (role == "partial input" and mesh is None):
            raise MeshError(f"the {role} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    require_reference_surface(gt_mesh)

    results: dict[str, float | None] = {name: None for name in METRIC_NAMES}
    if pred_sdf is not None:
        results["iou"] = iou(pred_sdf, gt_sdf)
    partial_is_empty = partial_mesh is not None and is_empty_surface(partial_mesh)
    if is_empty_surface(pred_mesh):
        results.update(precision=0.0, recall=0.0, f1=0.0, cmp=0.0, cd=math.inf, hd=math.inf, nc=0.0)
        results["in"] = 100.0
        if partial_mesh is not None:
            results["uhd"] = 0.0 if partial_is_empty else math.inf
        return results

    pred_rng, gt_rng, partial_rng = sampling_streams(config.seed)
    gt_points, gt_normals = sample_surface(gt_mesh, config.points, seed=gt_rng)
    diagonal = float(np.linalg.norm(gt_mesh.bounds[1] - gt_mesh.bounds[0]))
    pred_points, pred_normals = sample_surface(pred_mesh, config.points, seed=pred_rng)
    partial_points = None
    if partial_mesh is not None:
        partial_points = (
            np.empty((0, 3)) if partial_is_empty else sample_surface(partial_mesh, config.points, seed=partial_rng)[0]
        )
    results.update(
        surface_metrics(pred_points, pred_normals, gt_points, gt_normals, diagonal, partial_points, config)
    )
    return results


def sampling_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """The random streams :func:`compute_metrics` samples the prediction, the ground truth and the partial input
    from. They are independent, so that a mesh compared with itself is not sampled at the very same points."""
    pred_rng, gt_rng, partial_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    return pred_rng, gt_rng, partial_rng


def surface_metrics(
    pred_points: np.ndarray,
    pred_normals: np.ndarray,
    gt_points: np.ndarray,
    gt_normals: np.ndarray,
    diagonal: float,
    partial_points: np.ndarray | None = None,
    config: MetricConfig = MetricConfig(),
) -> dict[str, float | None]:
    """The point-based metrics of :func:`compute_metrics` on given samples, each nearest-neighbour query done once.

    Args:
        pred_points, pred_normals: (P, 3) samples of the completion and their unit normals, in cube units.
        gt_points, gt_normals: (G, 3) samples of the ground truth and their unit normals, in cube units.
        diagonal: the ground-truth bounding-box diagonal in cube units; CD, HD and UHD are divided by it (CD by
            its square) so they read at the scale where that diagonal is 1.
        partial_points: (K, 3) samples of the partial input in cube units, or None (then ``uhd`` is None).
        config: thresholds (in cube units) and the IN angle.

    Returns:
        A dict with ``f1``, ``precision``, ``recall``, ``cmp``, ``cd``, ``hd``, ``uhd``, ``nc`` and ``in``.
    """
    if not diagonal > 0:
        raise MeshError(f"the ground-truth bounding-box diagonal must be positive, got {diagonal!r}")
    pred_tree = _tree(pred_points)
    d_pred_to_gt, nearest_gt = _tree(gt_points).query(pred_points, k=1, workers=-1)
    d_gt_to_pred, _ = pred_tree.query(gt_points, k=1, workers=-1)

    precision, recall, f1 = _f_score(d_pred_to_gt, d_gt_to_pred, config.f1_threshold)
    cosines = _abs_cosines(pred_normals, gt_normals[nearest_gt])
    results: dict[str, float | None] = {
        "f1": f1,
        "precision": precision,
        "recall": recall,
        "cmp": float(np.mean(d_gt_to_pred < config.cmp_threshold)),
        "cd": _chamfer(d_pred_to_gt, d_gt_to_pred) / diagonal**2,
        "hd": max(float(d_pred_to_gt.max()), float(d_gt_to_pred.max())) / diagonal,
        "uhd": None,
        "nc": float(np.mean(cosines)),
        "in": _inaccurate_percent(cosines, config.normal_angle_deg),
    }
    if partial_points is not None:
        uhd = 0.0 if len(partial_points) == 0 else float(pred_tree.query(partial_points, k=1, workers=-1)[0].max())
        results["uhd"] = uhd / diagonal
    return results


def _chamfer(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray) -> float:
    return 1000.0 * (float(np.mean(d_pred_to_gt**2)) + float(np.mean(d_gt_to_pred**2)))


def _f_score(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray, threshold: float) -> tuple[float, float, float]:
    precision = float(np.mean(d_pred_to_gt < threshold))
    recall = float(np.mean(d_gt_to_pred < threshold))
    f1 = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    return precision, recall, f1


def _abs_cosines(normals_a: np.ndarray, normals_b: np.ndarray) -> np.ndarray:
    # Face normals are unit length; clip so rounding cannot push arccos out of its domain.
    return np.clip(np.abs(np.einsum("ij,ij->i", normals_a, normals_b)), 0.0, 1.0)


def _inaccurate_percent(abs_cosines: np.ndarray, angle_deg: float) -> float:
    # angle > threshold  <=>  |cos| < cos(threshold); comparing cosines avoids an arccos per point.
    return 100.0 * float(np.mean(abs_cosines < math.cos(math.radians(angle_deg))))


def table_units(metrics: dict[str, float | None]) -> dict[str, float | None]:
    """Per-shape metrics in the units of the paper's tables: IN from percent (as computed here) to a fraction."""
    out = dict(metrics)
    if out.get("in") is not None:
        out["in"] = out["in"] / 100.0
    return out
