"""Diversity of sampled completions: the total mutual difference (TMD) of MPC (Wu et al. 2020) and ShapeFormer.

For K completions of one input, TMD is the mean over the samples of each one's mean Chamfer distance to the K - 1
others. It is 0 when every sample is the same shape and grows as they differ. The Chamfer distance is the one of
:mod:`poclab.geometry.metrics` (L2, squared distances, x 1000), at the scale where the ground truth's bounding-box
diagonal is 1, so TMD reads in the units of the CD column beside it.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import trimesh

from poclab.errors import MeshError
from poclab.geometry.metrics import _chamfer, _tree
from poclab.geometry.surface_sampling import DEFAULT_POINTS, is_empty_surface, sample_surface


def total_mutual_difference(point_sets: Sequence[np.ndarray], diagonal: float = 1.0) -> float | None:
    """TMD of K point sets (each (P_k, 3), in the units of ``diagonal``); None for fewer than two sets.

    A set with no points (an empty completion) is infinitely far from every other, so TMD is then ``inf``. Each
    pair's Chamfer distance is computed once (it is symmetric), with one k-d tree per set.
    """
    k = len(point_sets)
    if k < 2:
        return None
    if not diagonal > 0:
        raise MeshError(f"the bounding-box diagonal must be positive, got {diagonal!r}")
    if any(len(points) == 0 for points in point_sets):
        return math.inf
    trees = [_tree(np.asarray(points)) for points in point_sets]
    pair = np.zeros((k, k))
    for i in range(k):
        for j in range(i + 1, k):
            d_ij = trees[j].query(point_sets[i], k=1, workers=-1)[0]
            d_ji = trees[i].query(point_sets[j], k=1, workers=-1)[0]
            pair[i, j] = pair[j, i] = _chamfer(d_ij, d_ji) / diagonal**2
    return float(pair.sum() / (k * (k - 1)))  # the mean over i of the mean over j != i


def mesh_tmd(meshes: Sequence[trimesh.Trimesh], gt_mesh: trimesh.Trimesh, points: int = DEFAULT_POINTS,
             seed: int = 0) -> float | None:
    """TMD of K completed meshes, each sampled at ``points`` surface points (seeded per sample), at the scale of
    ``gt_mesh``'s bounding-box diagonal."""
    diagonal = float(np.linalg.norm(gt_mesh.bounds[1] - gt_mesh.bounds[0]))
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(meshes))]
    sets = [np.empty((0, 3)) if is_empty_surface(mesh) else sample_surface(mesh, points, seed=rng)[0]
            for mesh, rng in zip(meshes, streams)]
    return total_mutual_difference(sets, diagonal)
