"""A quality floor for the shipped tiny models: weights or code that make them worse fail here.

On a fixed subset of the embedded test split (the first 2 test shapes of each of the 8 categories, 16 shapes at
64^3), the shipped P-VAE and SLT are scored as ``poclab evaluate`` scores one shape: the ground truth surface is
the marching cubes of its SDF grid, metrics use :class:`MetricConfig` with the evaluation's default points and
seed. The means must stay above floors set a little under what these weights score today (0.02 for the IoU, 0.03
for an F1), which leaves room for the rounding of another CPU or thread count, not for a real regression.
"""

from __future__ import annotations

import numpy as np
import pytest

from poclab.complete.completer import Completer
from poclab.complete.shape_input import surface_mesh
from poclab.data.subset import split_subset
from poclab.geometry.metrics import MetricConfig, compute_metrics, iou
from poclab.geometry.surface_sampling import DEFAULT_POINTS

PER_CATEGORY = 2
RESOLUTION = 64  # the shipped tiny preset's grid
METRICS = MetricConfig(points=DEFAULT_POINTS, seed=0)
MASK_SEED = 0
FLOORS = {
    ("recon", "iou"): 0.90,
    ("half", "f1"): 0.77,
    ("r50", "f1"): 0.89,
}

pytestmark = pytest.mark.slow  # 48 model passes at 64^3 and 48 surface comparisons: about a minute on two cores


@pytest.fixture(scope="module")
def scores() -> dict[tuple[str, str], dict[str, float]]:
    """(task, metric) -> {shape id: value} for the P-VAE reconstruction IoU and the F1 of each task's completion."""
    shapes = split_subset("test", per_category=PER_CATEGORY, resolution=RESOLUTION, progress=False)
    assert len(shapes) == 16
    completer = Completer.from_checkpoints()
    assert completer.config.resolution == RESOLUTION
    out: dict[tuple[str, str], dict[str, float]] = {key: {} for key in FLOORS}
    for shape in shapes:
        out["recon", "iou"][shape.id] = iou(completer.reconstruct(shape.sdf), shape.sdf)
        truth = surface_mesh(shape.sdf)
        for task in ("half", "r50"):
            result = completer.complete_task(shape.sdf, task, seed=MASK_SEED)
            out[task, "f1"][shape.id] = compute_metrics(result.mesh, truth, config=METRICS)["f1"]
    return out


@pytest.mark.parametrize("key", list(FLOORS), ids=[f"{task}-{metric}" for task, metric in FLOORS])
def test_shipped_models_stay_above_their_quality_floor(scores, key):
    values = scores[key]
    mean = float(np.mean(list(values.values())))
    worst = min(values, key=values.get)
    task, metric = key
    assert mean >= FLOORS[key], (
        f"mean {metric} of {task} on {len(values)} test shapes fell to {mean:.4f}, under its floor {FLOORS[key]} "
        f"(worst: {worst} at {values[worst]:.4f})"
    )
