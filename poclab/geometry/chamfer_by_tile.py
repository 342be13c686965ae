"""Where a Chamfer distance comes from: each tile's share of the CD of :func:`~poclab.geometry.metrics.compute_metrics`.

A mean CD over a data set is often set by a few shapes, and a shape's CD by a few of its tiles. The CD is a sum of
two means of squared nearest-neighbour distances, completion -> ground truth (which spurious parts raise) and ground
truth -> completion (which missing parts raise); each mean splits exactly into one term per tile of the query
points (:func:`~poclab.geometry.tiles.point_tiles`). The samples are the ones ``compute_metrics`` draws for the
same :class:`~poclab.geometry.metrics.MetricConfig`, so the shares sum to the CD it reports.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from poclab.geometry.metrics import MetricConfig, require_reference_surface, sampling_streams
from poclab.geometry.surface_sampling import is_empty_surface, sample_surface
from poclab.geometry.tiles import point_tiles


def chamfer_by_tile(
    pred_mesh: trimesh.Trimesh, gt_mesh: trimesh.Trimesh, tiles_per_axis: int, config: MetricConfig = MetricConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Each tile's share of the CD, per direction: two (T^3,) arrays in token order that sum to the CD.

    Args:
        pred_mesh, gt_mesh: the completion and the ground truth in cube coordinates.
        tiles_per_axis: T, the tiles per axis of the grid the shares are counted in.
        config: points and seed, as given to ``compute_metrics``.

    Returns:
        ``(to_truth, to_completion)``: the completion -> ground truth term summed over the tiles that hold the
        completion's samples, and the ground truth -> completion term over the tiles of the ground truth's samples,
        both x 1000 at the scale where the ground truth's bounding-box diagonal is 1, like the CD. An empty
        completion gets zeros and ``inf`` everywhere (its CD is ``inf``).

    Raises:
        MeshError: the ground truth has no surface.
    """
    n_tiles = int(tiles_per_axis) ** 3
    require_reference_surface(gt_mesh)
    if is_empty_surface(pred_mesh):
        return np.zeros(n_tiles), np.full(n_tiles, np.inf)
    pred_rng, gt_rng, _ = sampling_streams(config.seed)
    gt_points, _ = sample_surface(gt_mesh, config.points, seed=gt_rng)
    pred_points, _ = sample_surface(pred_mesh, config.points, seed=pred_rng)
    diagonal = float(np.linalg.norm(gt_mesh.bounds[1] - gt_mesh.bounds[0]))
    shares = []
    for queries, reference in ((pred_points, gt_points), (gt_points, pred_points)):
        squared = (cKDTree(reference).query(queries, k=1, workers=-1)[0] / diagonal) ** 2
        shares.append(np.bincount(point_tiles(queries, tiles_per_axis), weights=1000.0 * squared / len(queries),
                                  minlength=n_tiles))
    return shares[0], shares[1]
