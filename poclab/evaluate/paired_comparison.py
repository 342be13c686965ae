"""Is one checkpoint better than another, or is the difference noise? A paired comparison of two evaluations.

Two runs of ``poclab evaluate --json`` on the same split (same shapes, same seeded masks, same surface points) pose
the same completion problems; only the models differ. Comparing the table's numbers alone hides how much of a
difference a few shapes make: a mean CD over 64 shapes is often set by one or two of them. For one task, one
method and one metric this module reports

- both aggregates as the table computes them (the mean over categories of per-category means) and their
  difference ``b - a``;
- a paired, stratified bootstrap interval of that difference: shapes are resampled with replacement within each
  category (the aggregate weighs every category alike, so each keeps its count), the same draw for both reports,
  ``resamples`` times from ``seed``;
- how many shapes each report scores better, and the ties, with the two-sided sign test's p-value (the
  binomial test of those counts, ties left out): does one report score better on more shapes than chance gives?

An infinite value (an empty completion's CD or HD) makes an aggregate infinite; the interval is then undefined and
left out, while the shape counts stay meaningful. So is it when a category has a single shape: resampled within
its category, that shape would always be drawn, and its variation would not show in the interval. Metrics where
lower is better: CD, HD, UHD and IN (the paper's tables mark IN with a down arrow); higher: IoU, F1, NC, CMP.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import binomtest

from poclab.errors import PoclabError
from poclab.geometry.metrics import table_units

LOWER_IS_BETTER = ("cd", "hd", "uhd", "in")
HIGHER_IS_BETTER = ("iou", "f1", "nc", "cmp")


@dataclass(frozen=True)
class PairedDifference:
    """Report ``b`` against report ``a`` on one (task, method, metric); ``difference`` is ``b - a``."""

    task: str
    method: str  # report a's row, and report b's unless method_b names another
    method_b: str
    metric: str
    a: float
    b: float
    difference: float
    interval: tuple[float, float] | None  # bootstrap interval of the difference; None: see no_interval
    level: float
    b_better: int
    a_better: int
    ties: int
    n_shapes: int
    sign_test_p: float  # two-sided binomial test of b_better against a_better (1.0 when every shape ties)
    no_interval: str | None = None  # why ``interval`` is None

    def format_line(self) -> str:
        """One line: both aggregates, the difference with its interval, and the shape counts."""
        interval = f"no interval ({self.no_interval})" if self.interval is None else (
            f"{self.level:.0%} interval [{self.interval[0]:+.4f}, {self.interval[1]:+.4f}]")
        rows = self.method if self.method_b == self.method else f"{self.method} vs {self.method_b}"
        return (f"{self.task:5s} {rows} {self.metric.upper()}: a {self.a:.4f}  b {self.b:.4f}  "
                f"b - a {self.difference:+.4f}, {interval}; b better on {self.b_better} of {self.n_shapes} shapes, "
                f"a on {self.a_better}, {self.ties} ties (sign test p = {self.sign_test_p:.2g})")


def shape_values(report: Mapping[str, Any], task: str, method: str, metric: str) -> dict[str, tuple[str, float]]:
    """``{shape_id: (category, value)}`` of one (task, method, metric) in a ``poclab evaluate --json`` report.

    Values are in the table's units (:func:`poclab.geometry.metrics.table_units`: IN, stored per shape in percent,
    becomes a fraction); the report's ``"inf"`` strings become ``math.inf``.
    """
    if "shapes" not in report:
        raise PoclabError("the report has no per-shape scores ('shapes'); pass the output of poclab evaluate --json")
    found: dict[str, tuple[str, float]] = {}
    for entry in report["shapes"]:
        if entry["task"] != task or entry["method"] != method:
            continue
        value = entry["metrics"].get(metric)
        if value is None:
            raise PoclabError(f"shape {entry['shape_id']} has no {metric!r} for {method} on {task}")
        found[entry["shape_id"]] = (entry["category"], float(table_units({metric: float(value)})[metric]))
    if not found:
        raise PoclabError(f"the report has no scores of {method!r} on task {task!r}; "
                          "evaluate that task (and that method) first")
    return found


def category_mean(values: np.ndarray, categories: np.ndarray) -> float:
    """The table's aggregate: the mean over categories of the per-category means of ``values`` (N,)."""
    return float(np.mean([values[categories == c].mean() for c in np.unique(categories)]))


def paired_difference(
    report_a: Mapping[str, Any],
    report_b: Mapping[str, Any],
    task: str,
    metric: str = "cd",
    method: str = "SLT",
    method_b: str | None = None,
    resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> PairedDifference:
    """Compare ``report_b`` with ``report_a`` (both ``poclab evaluate --json`` outputs) shape by shape.

    ``method`` is the row compared (``"SLT"``, ``"retrieval"``, ...); ``method_b``, when given, is report b's row
    instead, so that two rows of one report can be compared (pass the same report twice: retrieval against SLT).

    Raises:
        PoclabError: the metric is not one of the table's, the reports score different shapes, or one lacks the
            task or method.
    """
    if metric not in LOWER_IS_BETTER + HIGHER_IS_BETTER:
        raise PoclabError(f"cannot compare {metric!r}; compare one of "
                          f"{', '.join(LOWER_IS_BETTER + HIGHER_IS_BETTER)}")
    if resamples < 1 or not 0.0 < level < 1.0:
        raise PoclabError(f"need resamples >= 1 and 0 < level < 1, got {resamples} and {level}")
    method_b = method if method_b is None else method_b
    a, b = shape_values(report_a, task, method, metric), shape_values(report_b, task, method_b, metric)
    if a.keys() != b.keys():
        only = sorted(a.keys() ^ b.keys())
        raise PoclabError(f"the reports score different shapes ({len(only)} in one only, e.g. {only[0]}); "
                          "evaluate both checkpoints on the same split")
    ids = sorted(a)
    categories = np.array([a[i][0] for i in ids])
    values_a = np.array([a[i][1] for i in ids])
    values_b = np.array([b[i][1] for i in ids])
    sign = -1.0 if metric in LOWER_IS_BETTER else 1.0
    gain = sign * (values_b - values_a)  # > 0 where b is better; nan where both are infinite
    with np.errstate(invalid="ignore"):
        b_better, a_better = int(np.sum(gain > 0)), int(np.sum(gain < 0))
    agg_a, agg_b = category_mean(values_a, categories), category_mean(values_b, categories)
    members = [np.flatnonzero(categories == c) for c in np.unique(categories)]
    interval, no_interval = None, None
    if not (np.isfinite(values_a).all() and np.isfinite(values_b).all()):
        no_interval = "infinite values"
    elif min(len(m) for m in members) < 2:
        no_interval = "a category with a single shape"
    else:
        rng = np.random.default_rng(seed)
        differences = np.empty(resamples)
        for r in range(resamples):  # one draw per category, the same shapes for both reports (paired)
            picks = [rng.choice(m, size=len(m), replace=True) for m in members]
            differences[r] = np.mean([values_b[p].mean() - values_a[p].mean() for p in picks])
        tail = (1.0 - level) / 2.0
        interval = (float(np.quantile(differences, tail)), float(np.quantile(differences, 1.0 - tail)))
    decided = b_better + a_better
    sign_test_p = float(binomtest(b_better, decided).pvalue) if decided else 1.0
    return PairedDifference(task, method, method_b, metric, agg_a, agg_b, agg_b - agg_a, interval, level, b_better,
                            a_better, len(ids) - decided, len(ids), sign_test_p, no_interval)
