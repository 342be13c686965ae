"""The paper's completion table (Table 2) and P-VAE reconstruction table (Table 4), with our baselines.

For every shape of a split and every task, the SLT completion and the two baselines of
:mod:`poclab.evaluate.baselines` ("input only", "retrieval", which never retrieves the query's own id, so even
an evaluation of the training split is fair) are scored with
:func:`poclab.geometry.metrics.compute_metrics` against the ground truth:

- meshes are marching cubes of the completed grid and of the ground-truth grid, in cube units;
- the partial input for UHD is the ground-truth surface inside the given tiles
  (:func:`poclab.complete.shape_input.partial_mesh`);
- the masks are :func:`poclab.models.masks.task_mask`; every tile of the given region is given, empty or not (the
  known-empty rule of :mod:`poclab.models.masks`), to the SLT and to both baselines; R25/R50/R75 masks are drawn per shape
  with a seed derived from (``seed``, shape index), so every shape gets its own random mask and the table is
  reproducible;
- a row's numbers are the **mean over categories of the per-category means** (as the paper reports "the mean over
  all categories"), so a category with many shapes weighs as much as one with few; beside them, each row has the
  median CD over all its shapes (``TableRow.median_cd``), since a few hard shapes can set a mean CD.

IN is returned in percent by ``compute_metrics``; the table shows it as a fraction (0-1), the unit of the paper's
numbers (0.4196 for Half in Table 2), so that ours and the paper's sit side by side. An empty completion (no zero
crossing) scores CD = HD = UHD = inf, which then shows in its row's mean: a failure is not averaged away.

Given an SLT-AD model, ``evaluate`` adds the three rows of the paper's refined-latent experiment per task
(``SLT-AD``, ``SLT + SLT-AD``, ``SLT-AD + SLT-AD``, :mod:`poclab.complete.slt_ad`) next to the SLT's, and the paper's
Table 5 rows (appendix A.1) beside them (Half and Oct only: the paper ran no other task).

Surface metrics use ``points`` samples per mesh (default 100k rather than the paper's 1M of appendix B, so that a
split evaluates in minutes on a CPU). Fewer points bias F1 down by the sample spacing alone (``docs/metrics.md``).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from tqdm.auto import tqdm

from poclab.errors import MaskError
from poclab.geometry.metrics import MetricConfig, compute_metrics, table_units
from poclab.geometry.surface_sampling import DEFAULT_POINTS
from poclab.models.masks import TASKS, task_mask
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.evaluate.baselines import input_only, retrieval
from poclab.complete.completer import Completer
from poclab.complete.shape_input import partial_mesh, surface_mesh
from poclab.complete.slt_ad import AD_PLUS_AD, PAPER_SLT_AD, SLT_AD, SLT_PLUS_AD, VariantCompleter
from poclab.complete.sampling import SampledCompleter
from poclab.evaluate.sampled_rows import SAMPLER, best_of, sampled_rows

TASK_NAMES = tuple(t.lower() for t in TASKS)  # half, oct, r25, r50, r75
TABLE_METRICS = ("iou", "f1", "cd", "hd", "nc", "in", "cmp", "uhd", "tmd")  # tmd: the sampler's row alone
SLT, INPUT_ONLY, RETRIEVAL, PVAE_RECON, PAPER = "SLT", "input only", "retrieval", "P-VAE recon", "paper"
AD_VARIANTS = (SLT_AD, SLT_PLUS_AD, AD_PLUS_AD)  # the SLT-AD rows of the paper's Table 5 (the SLT row is SLT's)

# Paper, Table 2 "Shape Completion" (ShapeNet, 55 categories, 128^3) and Table 4 "P-VAE encode-decode performance".
PAPER_COMPLETION: dict[str, dict[str, float]] = {
    "half": dict(iou=0.7466, f1=0.8468, cd=1.0221, hd=0.0765, nc=0.9200, **{"in": 0.4196}, cmp=0.9067),
    "oct": dict(iou=0.5884, f1=0.7336, cd=1.2467, hd=0.0966, nc=0.8589, **{"in": 0.6034}, cmp=0.8404),
    "r75": dict(iou=0.9153, f1=0.9792, cd=0.2258, hd=0.0452, nc=0.9677, **{"in": 0.2862}, cmp=0.9905),
    "r50": dict(iou=0.8650, f1=0.9495, cd=0.4829, hd=0.0595, nc=0.9504, **{"in": 0.3512}, cmp=0.9751),
    "r25": dict(iou=0.7645, f1=0.8677, cd=0.8567, hd=0.0789, nc=0.9183, **{"in": 0.4512}, cmp=0.9329),
}
PAPER_PVAE: dict[str, float] = dict(iou=0.9482, f1=0.9931, cd=0.0001, hd=0.0264)
# The paper reports UHD only on another benchmark (Table 3: the 13-category ShapeNet subset of MPC, SLT on all 13
# categories), so it is kept apart from the rows above and printed as a note.
PAPER_UHD_13_CATEGORIES: dict[str, float] = {"half": 0.0379, "oct": 0.0399}


class ShapeLike(Protocol):
    """What the evaluation reads of a shape (a :class:`poclab.data.dataset.ShapeRecord` fits)."""

    id: str
    category: str
    sdf: np.ndarray


@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate: ``tasks``, ``points`` per surface, the ``seed`` of masks and surface samples, and which rows
    (``slt``: the SLT completions; ``baselines``: input only and, given an index, retrieval; ``vae_recon``;
    ``samples`` K > 0 with a sampler: the rows of :mod:`poclab.evaluate.sampled_rows`)."""

    tasks: tuple[str, ...] = TASK_NAMES
    points: int = DEFAULT_POINTS
    seed: int = 0
    slt: bool = True
    baselines: bool = True
    vae_recon: bool = True
    samples: int = 0

    def __post_init__(self) -> None:
        if self.samples < 0:
            raise MaskError(f"samples must be >= 0, got {self.samples}")
        unknown = [t for t in self.tasks if t not in TASK_NAMES]
        if unknown:
            raise MaskError(f"unknown task(s) {', '.join(unknown)}; choose from {', '.join(TASK_NAMES)}")


@dataclass(frozen=True)
class TableRow:
    """One row: ``method`` on ``task`` (``"recon"`` for the P-VAE row); ``metrics`` are means of category means.

    ``median_cd`` is the median CD over the row's shapes, pooled (None for the paper's rows, which do not give one):
    a mean CD is often set by a few shapes, and the median shows what a typical completion scores.
    """

    method: str
    task: str
    metrics: dict[str, float | None]
    n_shapes: int
    per_category: dict[str, dict[str, float | None]] = field(default_factory=dict)
    median_cd: float | None = None


@dataclass(frozen=True)
class EvaluationReport:
    """The table's ``rows`` (paper rows included) and every per-shape score in ``shapes``."""

    rows: tuple[TableRow, ...]
    shapes: tuple[dict[str, Any], ...]
    config: EvaluationConfig

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (inf and NaN become strings so the file stays valid JSON)."""
        return {
            "aggregation": "mean over categories of per-category means",
            "in_unit": "fraction (0-1) in rows; percent in per-shape scores",
            "points": self.config.points,
            "seed": self.config.seed,
            "rows": [json_safe(row.__dict__) for row in self.rows],
            "paper_uhd_13_categories": PAPER_UHD_13_CATEGORIES,
            "shapes": [json_safe(s) for s in self.shapes],
        }

    def format_table(self) -> str:
        """An aligned text table, grouped by task, the paper's row under ours."""
        shown = [m for m in TABLE_METRICS if m != "tmd" or any(r.metrics.get("tmd") is not None for r in self.rows)]
        head = ["task", "method", "n"] + [m.upper() for m in shown] + ["CD MEDIAN"]
        lines = [head]
        for row in self.rows:
            cells = [row.task, row.method, str(row.n_shapes) if row.n_shapes else "-"]
            lines.append(cells + [_format_value(row.metrics.get(m)) for m in shown]
                         + [_format_value(row.median_cd)])
        widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
        text = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths)))
                for line in lines]
        text.insert(1, "-" * len(text[0]))
        text.append("Means over categories of per-category means (CD MEDIAN: over all shapes); IN as a fraction; "
                    f"{self.config.points} points per surface. Paper UHD (13-category ShapeNet subset): "
                    + ", ".join(f"{t} {v}" for t, v in PAPER_UHD_13_CATEGORIES.items()) + ".")
        return "\n".join(text)


def evaluate(
    completer: Completer,
    shapes: Sequence[ShapeLike],
    config: EvaluationConfig = EvaluationConfig(),
    retrieval_index: RetrievalIndex | None = None,
    progress: bool = True,
    slt_ad: VariantCompleter | None = None,
    sampled: SampledCompleter | None = None,
) -> EvaluationReport:
    """Score every shape on every task (see the module docstring) and aggregate the table.

    ``slt_ad`` (over the same P-VAE and SLT as ``completer``) adds the rows of the SLT-AD variants; ``sampled``
    (over the same P-VAE) with ``config.samples`` K > 0 the rows of K sampled completions, their draws seeded per
    shape like the masks.
    """
    metric_config = MetricConfig(points=config.points, seed=config.seed)
    t = completer.tiles_per_axis
    scores: list[dict[str, Any]] = []
    for index, shape in enumerate(tqdm(shapes, desc="evaluate", disable=not progress)):
        gt_sdf = shape.sdf
        gt_mesh = surface_mesh(gt_sdf)

        def score(method: str, task: str, pred_sdf: np.ndarray, pred_mesh, partial=None) -> None:
            metrics = compute_metrics(pred_mesh, gt_mesh, partial, pred_sdf, gt_sdf, metric_config)
            scores.append(dict(shape_id=shape.id, category=shape.category, method=method, task=task, metrics=metrics))

        if config.vae_recon:
            recon = completer.reconstruct(gt_sdf)
            score(PVAE_RECON, "recon", recon, surface_mesh(recon))
        for task in config.tasks:
            mask = task_mask(task, t, mask_seed(config.seed, index))
            partial = partial_mesh(gt_mesh, mask, t)
            if config.slt:
                result = completer.complete(gt_sdf, mask)
                score(SLT, task, result.sdf, result.mesh, partial)
            for variant in () if slt_ad is None else AD_VARIANTS:
                result = slt_ad.complete(gt_sdf, mask, variant)
                score(variant, task, result.sdf, result.mesh, partial)
            if sampled is not None and config.samples > 0:
                sampled_rows(sampled, config.samples, gt_sdf, gt_mesh, mask, partial, metric_config,
                             mask_seed(config.seed, index), retrieval_index if config.baselines else None, shape.id,
                             lambda method, metrics: scores.append(dict(shape_id=shape.id, category=shape.category,
                                                                        method=method, task=task, metrics=metrics)))
            if config.baselines:
                base = input_only(gt_sdf, mask, completer.config.tile_size)
                score(INPUT_ONLY, task, base.sdf, base.mesh, partial)
                if retrieval_index is not None:
                    base = retrieval(completer, retrieval_index, gt_sdf, mask, exclude_id=shape.id)
                    score(RETRIEVAL, task, base.sdf, base.mesh, partial)
    return EvaluationReport(tuple(aggregate(scores, config.tasks, config.samples)), tuple(scores), config)


def mask_seed(seed: int, index: int) -> int:
    """The mask seed of shape ``index``: independent streams per shape, reproducible from ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def aggregate(scores: Sequence[dict[str, Any]], tasks: Sequence[str], samples: int = 0) -> list[TableRow]:
    """Rows of the table from per-shape scores: per (method, task), the mean over categories of category means.

    The P-VAE row comes first, then each task's rows; every group ends with the paper's row (the paper's SLT) and,
    when SLT-AD variants were scored, the paper's rows of those variants (``paper SLT-AD``, ...).
    """
    groups: dict[tuple[str, str], dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for s in scores:
        groups[(s["method"], s["task"])][s["category"]].append(table_units(s["metrics"]))
    rows = []
    sections = [("recon", (PVAE_RECON,), PAPER_PVAE)]
    sampler_rows = (SAMPLER, best_of(samples, SAMPLER)) if samples else ()
    retrieval_rows = (RETRIEVAL, best_of(samples, RETRIEVAL)) if samples else (RETRIEVAL,)
    sections += [(task, (SLT, *AD_VARIANTS, *sampler_rows, INPUT_ONLY, *retrieval_rows), PAPER_COMPLETION[task])
                 for task in tasks]
    for task, methods, paper in sections:
        present = [m for m in methods if (m, task) in groups]
        for method in present:
            by_category = groups[(method, task)]
            per_category = {c: _mean_metrics(ms) for c, ms in sorted(by_category.items())}
            n = sum(len(ms) for ms in by_category.values())
            cds = [float(m["cd"]) for ms in by_category.values() for m in ms if m.get("cd") is not None]
            median_cd = float(np.median(cds)) if cds else None  # an empty completion's inf counts as the largest
            rows.append(TableRow(method, task, _mean_metrics(list(per_category.values())), n, per_category,
                                 median_cd))
        if present:
            rows.append(TableRow(PAPER, task, {m: paper.get(m) for m in TABLE_METRICS}, 0))
        for variant in (v for v in AD_VARIANTS if v in present and task in PAPER_SLT_AD[v]):
            numbers = PAPER_SLT_AD[variant][task]
            rows.append(TableRow(f"{PAPER} {variant}", task, {m: numbers.get(m) for m in TABLE_METRICS}, 0))
    return rows


def _mean_metrics(items: Sequence[dict[str, float | None]]) -> dict[str, float | None]:
    """Per-metric mean over ``items``, skipping None (UHD without a partial input, IoU without grids)."""
    out: dict[str, float | None] = {}
    for name in TABLE_METRICS:
        values = [float(d[name]) for d in items if d.get(name) is not None]
        out[name] = float(np.mean(values)) if values else None
    return out


def _format_value(value: float | None) -> str:
    if value is None:
        return "-"
    if math.isinf(value):
        return "inf"
    return f"{value:.4f}"


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float (inf, NaN) as a string, nested dicts and lists included: valid JSON."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value
