"""One shape, one mask: the partial input, the SLT's completion and the ground truth side by side, scored.

This is the single-shape view of :mod:`poclab.evaluate.evaluation`, with the same conventions: every grid is an
(N, N, N) SDF in cube units (negative inside); meshes are marching cubes in cube coordinates; the partial input is
the ground-truth surface inside the given tiles (:func:`poclab.complete.shape_input.partial_mesh`), which UHD is
measured from; masks are (T^3,) bool, True = unknown. Beside the SLT, the "input only" baseline (the given tiles
alone, nothing completed) is scored too, so a user sees what the model added.

Shapes come by name (:func:`named_shape_grid`): a synthetic category of :mod:`poclab.data.shapes` or a real mesh of
:mod:`poclab.data.real_meshes`; a user's own file goes through :func:`poclab.complete.shape_input.load_shape_grid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from poclab.errors import MeshError
from poclab.data.real_meshes import REAL_MESHES, real_mesh_path
from poclab.data.shapes import CATEGORIES, make_shape
from poclab.geometry.grid import Normalization
from poclab.geometry.mesh_io import save_mesh
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.sdf import mesh_to_sdf
from poclab.geometry.surface_sampling import DEFAULT_POINTS  # 100k, as `poclab evaluate`: fewer bias F1 and IN
from poclab.evaluate.baselines import input_only
from poclab.complete.completer import CompletionResult, Completer
from poclab.complete.shape_input import ShapeGrid, load_shape_grid, partial_mesh, surface_mesh

SHOWN_METRICS = ("iou", "f1", "cd", "hd", "nc", "in", "cmp", "uhd")
TABLE_LABELS = {"in": "IN%"}  # compute_metrics gives IN in percent; the evaluation tables show a fraction
SLT_ROW, INPUT_ONLY_ROW = "SLT", "input only"


@dataclass(frozen=True)
class Comparison:
    """A completion next to its ground truth.

    Attributes:
        result: the SLT's completion (its ``sdf``, ``mesh``, ``mask`` and ``timings`` in milliseconds).
        ground_truth: marching cubes of the full shape's grid, cube coordinates.
        partial: the ground-truth surface inside the given tiles, cube coordinates (what the model was shown).
        metrics: method name (:data:`SLT_ROW`, :data:`INPUT_ONLY_ROW`) -> the metrics of
            :func:`poclab.geometry.metrics.compute_metrics` (IN in percent; CD x 1000; CD, HD, UHD at the scale where
            the ground truth's bounding-box diagonal is 1).
        normalization: maps the source mesh's coordinates to the cube (None when the shape was made in the cube).
    """

    result: CompletionResult
    ground_truth: trimesh.Trimesh
    partial: trimesh.Trimesh
    metrics: dict[str, dict[str, float | None]]
    normalization: Normalization | None = None

    @property
    def latency_ms(self) -> float:
        """Wall time of the whole completion (encode, one SLT pass, decode, marching cubes) in milliseconds."""
        return self.result.timings["total"]

    def metrics_table(self, digits: int = 3) -> str:
        """The metrics as an aligned text table, one row per method (IN shown in percent, CD x 1000)."""
        head = ["method"] + [TABLE_LABELS.get(name, name.upper()) for name in SHOWN_METRICS]
        rows = [head] + [
            [method] + [_format(values.get(name), digits) for name in SHOWN_METRICS]
            for method, values in self.metrics.items()
        ]
        widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
        lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                 for row in rows]
        return "\n".join([lines[0], "-" * len(lines[0]), *lines[1:]])

    def export(self, path: str | Path, world: bool = True) -> Path:
        """Write the completed mesh (OBJ, PLY, STL, OFF or GLB by extension), atomically; returns the path.

        With ``world`` the mesh goes back into the source mesh's own coordinates (its units and position), else it
        stays in cube coordinates.

        Raises:
            MeshError: the completion is empty, or the file cannot be written there.
        """
        mesh = self.result.mesh.copy()
        if world and self.normalization is not None:
            mesh.vertices = self.normalization.invert(mesh.vertices)
        return save_mesh(mesh, path)


def compare(
    completer: Completer,
    sdf: np.ndarray,
    mask: np.ndarray,
    normalization: Normalization | None = None,
    points: int = DEFAULT_POINTS,
    seed: int = 0,
) -> Comparison:
    """Complete ``sdf`` (N, N, N, cube units, the full shape) from the tiles ``mask`` (T^3,) leaves given, and score
    it and the input-only baseline against the full shape with ``points`` surface samples (``seed``)."""
    sdf = np.asarray(sdf, dtype=np.float32)
    result = completer.complete(sdf, mask)
    ground_truth = surface_mesh(sdf)
    if len(ground_truth.faces) == 0:
        raise MeshError("the shape's SDF grid has no surface (no zero crossing); give a grid with inside and outside")
    partial = partial_mesh(ground_truth, result.mask, completer.tiles_per_axis)
    config = MetricConfig(points=points, seed=seed)
    baseline = input_only(sdf, result.mask, completer.config.tile_size)
    metrics = {
        SLT_ROW: compute_metrics(result.mesh, ground_truth, partial, result.sdf, sdf, config),
        INPUT_ONLY_ROW: compute_metrics(baseline.mesh, ground_truth, partial, baseline.sdf, sdf, config),
    }
    return Comparison(result, ground_truth, partial, metrics, normalization)


REAL_PREFIX = "real:"  # real meshes are named "real:bunny", so that "airplane" (a synthetic category) stays unique


def shape_names() -> tuple[str, ...]:
    """Every name :func:`named_shape_grid` accepts: the synthetic categories, then ``real:<name>`` real meshes."""
    return (*CATEGORIES, *(REAL_PREFIX + entry.name for entry in REAL_MESHES))


def named_shape_grid(name: str, resolution: int, seed: int = 0, sign: str = "winding") -> ShapeGrid:
    """The N^3 SDF grid of a synthetic category (drawn with ``seed``) or of a real mesh (``seed`` unused).

    A real mesh is named ``real:<name>`` (e.g. ``real:bunny``); a bare real-mesh name that is not also a category
    (``cow``, but not ``airplane``) is accepted too.

    Raises:
        MeshError: the name is neither (the message lists all names), or a real mesh's package is not installed.
    """
    if name in CATEGORIES:
        mesh = make_shape(name, seed)  # already normalized into the cube
        sdf = mesh_to_sdf(mesh, resolution, sign=sign).astype(np.float32)
        return ShapeGrid(sdf, None, Path(f"{name}-seed{seed}"))
    real = name[len(REAL_PREFIX):] if name.startswith(REAL_PREFIX) else name
    if real not in {entry.name for entry in REAL_MESHES}:
        raise MeshError(f"unknown shape {name!r}; choose one of {', '.join(shape_names())}")
    return load_shape_grid(real_mesh_path(real), resolution, sign=sign)


def _format(value: float | None, digits: int) -> str:
    if value is None:
        return "-"
    if math.isinf(value):
        return "inf"
    return f"{value:.{digits}f}"
