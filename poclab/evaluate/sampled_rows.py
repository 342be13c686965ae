"""The evaluation rows of sampled completions: ``sampler``, ``sampler best of K`` and ``retrieval best of K``.

For one shape and task (``poclab evaluate --samples K``):

- ``sampler``: the first of the K samples (:class:`~poclab.complete.sampling.SampledCompleter`, seeded per shape),
  scored like the SLT's completion; its metrics also carry ``tmd``, the diversity of all K samples
  (:func:`~poclab.geometry.diversity.mesh_tmd`, in CD units).
- ``sampler best of K``: of the K samples, the one with the lowest CD against the ground truth. A best-of-K row
  measures whether the truth is among what the model proposes (as MPC and ShapeFormer report), not what a user who
  cannot see the truth would get.
- ``retrieval best of K``: the same for the K training shapes nearest at the given tiles
  (:func:`~poclab.evaluate.baselines.retrieval_k`), the baseline that proposes K whole shapes.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from poclab.complete.sampling import SampledCompleter
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.evaluate.baselines import retrieval_k
from poclab.geometry.diversity import mesh_tmd
from poclab.geometry.metrics import MetricConfig, compute_metrics

SAMPLER = "sampler"


def best_of(k: int, method: str) -> str:
    """The row name of the best of ``k`` candidates of ``method``: ``"sampler best of 5"``."""
    return f"{method} best of {k}"


def lowest_cd(scored: list[dict]) -> dict:
    """The metrics with the lowest CD (the first on ties; an empty completion's inf CD loses to any finite one)."""
    cds = [math.inf if m["cd"] is None else m["cd"] for m in scored]
    return scored[int(np.argmin(cds))]


def sampled_rows(
    sampled: SampledCompleter,
    k: int,
    gt_sdf: np.ndarray,
    gt_mesh,
    mask: np.ndarray,
    partial,
    metric_config: MetricConfig,
    seed: int,
    retrieval_index: RetrievalIndex | None = None,
    exclude_id: str | None = None,
    score: Callable[[str, dict], None] = lambda method, metrics: None,
) -> None:
    """Score the rows of the module docstring for one shape and mask; ``score(method, metrics)`` records each."""
    samples = sampled.sample(gt_sdf, mask, k, seed=seed, exclude_id=exclude_id).samples
    scored = [compute_metrics(s.mesh, gt_mesh, partial, s.sdf, gt_sdf, metric_config) for s in samples]
    tmd = mesh_tmd([s.mesh for s in samples], gt_mesh, metric_config.points, metric_config.seed)
    score(SAMPLER, {**scored[0], "tmd": tmd})
    score(best_of(k, SAMPLER), lowest_cd(scored))
    if retrieval_index is not None:
        candidates = retrieval_k(sampled.completer, retrieval_index, gt_sdf, mask, k, exclude_id)
        score(best_of(k, "retrieval"), lowest_cd([compute_metrics(c.mesh, gt_mesh, partial, c.sdf, gt_sdf,
                                                                  metric_config) for c in candidates]))
