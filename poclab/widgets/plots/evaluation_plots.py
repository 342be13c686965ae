"""Static figures of an evaluation report: a metric per task (ours beside the paper's) and per category.

Both read an :class:`poclab.evaluate.evaluation.EvaluationReport` (its ``rows``: one per method and task, the means
over categories of per-category means, with the per-category means kept in ``per_category``). Bars are grouped by
task or category, one colour per method; the paper's number is a black tick across its task's group. A metric that
is infinite (CD, HD or UHD of an empty completion) or missing has no bar but a label ``inf`` or ``-`` at the base
of its slot, so a failure shows instead of vanishing.

Figures are built without pyplot (nothing global is left open), like :mod:`poclab.widgets.plots.static`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from poclab.errors import PoclabError
from poclab.evaluate.evaluation import PAPER

RECON = "recon"  # the task name of the P-VAE reconstruction rows
HIGHER_IS_BETTER = {"iou": True, "f1": True, "nc": True, "cmp": True, "cd": False, "hd": False, "in": False,
                    "uhd": False}


def methods_of(report, task: str | None = None) -> list[str]:
    """Methods with rows in ``report`` (on ``task``, or on any completion task), in table order, paper excluded."""
    seen: list[str] = []
    for row in report.rows:
        if row.method.startswith(PAPER) or row.task == RECON or (task is not None and row.task != task):
            continue
        if row.method not in seen:
            seen.append(row.method)
    return seen


def tasks_of(report) -> list[str]:
    """Completion tasks of ``report`` in table order (the P-VAE's ``recon`` left out)."""
    return list(dict.fromkeys(row.task for row in report.rows if row.task != RECON))


def plot_metric_by_task(report, metric: str = "f1", *, ax: Axes | None = None) -> Figure:
    """One group of bars per task, one bar per method, and the paper's value as a black tick (mean over categories)."""
    metric = _check_metric(report, metric)
    tasks, methods = tasks_of(report), methods_of(report)
    values = {(row.method, row.task): row.metrics.get(metric) for row in report.rows}
    ax = ax or Figure(figsize=(6.4, 3.4), layout="constrained").add_subplot()
    handles = _grouped_bars(ax, tasks, methods, lambda method, task: values.get((method, task)))
    papers = [(i, values[(PAPER, task)]) for i, task in enumerate(tasks) if values.get((PAPER, task)) is not None]
    if papers:
        x, y = np.array(papers).T
        handles.append(ax.hlines(y, x - 0.4, x + 0.4, colors="black", linewidth=2.0, label=PAPER))
    _finish(ax, metric, f"{metric.upper()} per task (mean over categories)", handles)
    return ax.figure


def plot_metric_by_category(report, task: str, metric: str = "f1", *, ax: Axes | None = None) -> Figure:
    """One group of bars per category for ``task``, one bar per method (each bar a per-category mean)."""
    metric = _check_metric(report, metric)
    rows = {row.method: row for row in report.rows if row.task == task and not row.method.startswith(PAPER)}
    if not rows:
        raise PoclabError(f"the report has no rows for task {task!r}; it holds {', '.join(tasks_of(report))}")
    methods = methods_of(report, task)
    categories = sorted({c for row in rows.values() for c in row.per_category})
    ax = ax or Figure(figsize=(max(6.4, 0.8 * len(categories) + 1.5), 3.4), layout="constrained").add_subplot()
    handles = _grouped_bars(ax, categories, methods,
                            lambda method, cat: rows[method].per_category.get(cat, {}).get(metric))
    _finish(ax, metric, f"{metric.upper()} per category, {task} task", handles)
    return ax.figure


def plot_evaluation(report, metrics: Sequence[str] = ("iou", "f1", "cd")) -> Figure:
    """:func:`plot_metric_by_task` for several metrics side by side, one panel each."""
    if not metrics:
        raise PoclabError("name at least one metric to plot, e.g. ('iou', 'f1')")
    fig = Figure(figsize=(4.2 * len(metrics), 3.4), layout="constrained")
    for metric, ax in zip(metrics, np.atleast_1d(fig.subplots(1, len(metrics)))):
        plot_metric_by_task(report, metric, ax=ax)
    return fig


def _check_metric(report, metric: str) -> str:
    if metric not in HIGHER_IS_BETTER:
        raise PoclabError(f"unknown metric {metric!r}; choose one of {', '.join(HIGHER_IS_BETTER)}")
    if not tasks_of(report):
        raise PoclabError("the report has no completion rows to plot; evaluate at least one task")
    return metric


def _grouped_bars(ax: Axes, groups: Sequence[str], methods: Sequence[str], value_of) -> list[Patch]:
    """Bars at x = group index + offset per method; non-finite or missing values get a text label instead.

    Returns one legend handle per method."""
    handles = []
    width = 0.8 / max(1, len(methods))
    colors = [f"C{i}" for i in range(len(methods))]
    for m, method in enumerate(methods):
        x = np.arange(len(groups)) - 0.4 + width * (m + 0.5)
        heights = [value_of(method, g) for g in groups]
        finite = [h is not None and math.isfinite(h) for h in heights]
        ax.bar(x[finite], [h for h, ok in zip(heights, finite) if ok], width, color=colors[m], label=method)
        handles.append(Patch(color=colors[m], label=method))  # a legend entry even when no bar is finite
        for xi, h, ok in zip(x, heights, finite):
            if not ok:
                ax.text(xi, 0.0, "-" if h is None else "inf", ha="center", va="bottom", fontsize=7,
                        color=colors[m], rotation=90)
    ax.set_xticks(np.arange(len(groups)), list(groups))
    return handles


def _finish(ax: Axes, metric: str, title: str, handles: list) -> None:
    better = "higher" if HIGHER_IS_BETTER[metric] else "lower"
    ax.set_ylabel(f"{metric.upper()} ({better} is better)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    # below the axes, where it never hides a bar or the paper's tick
    ax.legend(handles=handles, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4, frameon=False)
