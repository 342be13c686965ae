"""Evaluation figures draw the report's numbers: bars = table rows or category means, ticks = the paper's values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from poclab.errors import PoclabError
from poclab.evaluate.evaluation import PAPER_COMPLETION, EvaluationConfig, EvaluationReport, aggregate
from poclab.widgets.plots.evaluation_plots import (
    methods_of, plot_evaluation, plot_metric_by_category, plot_metric_by_task, tasks_of,
)

TASKS = ("half", "r50")
METHODS = ("SLT", "input only")
CATEGORIES = ("chair", "lamp", "vase")


def fake_scores() -> list[dict]:
    """Per-shape scores with random metrics; the SLT's CD on vase Half is inf (an empty completion)."""
    rng = np.random.default_rng(0)
    scores = []
    for task in TASKS:
        for method in METHODS:
            for c, category in enumerate(CATEGORIES):
                for k in range(c + 1):  # categories of 1, 2 and 3 shapes
                    metrics = {m: float(rng.uniform(0.1, 0.9)) for m in ("iou", "f1", "cd", "hd", "nc", "cmp", "uhd")}
                    metrics["in"] = float(rng.uniform(10, 90))
                    if (task, method, category) == ("half", "SLT", "vase"):
                        metrics["cd"] = math.inf
                    scores.append(dict(shape_id=f"{category}{k}", category=category, method=method, task=task,
                                       metrics=metrics))
    return scores


@pytest.fixture(scope="module")
def report() -> EvaluationReport:
    scores = fake_scores()
    return EvaluationReport(tuple(aggregate(scores, TASKS)), tuple(scores), EvaluationConfig(tasks=TASKS))


def bar_heights(ax, label: str) -> list[float]:
    container = next(c for c in ax.containers if c.get_label() == label)
    return [patch.get_height() for patch in container.patches]


def test_report_structure(report):
    assert tasks_of(report) == list(TASKS) and methods_of(report) == list(METHODS)


def test_bars_per_task_are_the_table_rows_and_ticks_the_paper(report):
    ax = plot_metric_by_task(report, "f1").axes[0]
    for method in METHODS:
        expected = [next(r.metrics["f1"] for r in report.rows if (r.method, r.task) == (method, t)) for t in TASKS]
        np.testing.assert_allclose(bar_heights(ax, method), expected)
    paper = next(c for c in ax.collections if c.get_label() == "paper")
    ticks = [segment[0][1] for segment in paper.get_segments()]
    np.testing.assert_allclose(ticks, [PAPER_COMPLETION[t]["f1"] for t in TASKS])
    assert [t.get_text() for t in ax.get_xticklabels()] == list(TASKS)


def test_category_bars_are_plain_means_of_the_shapes(report):
    ax = plot_metric_by_category(report, "r50", "iou").axes[0]
    for method in METHODS:
        expected = [np.mean([s["metrics"]["iou"] for s in report.shapes
                             if (s["method"], s["task"], s["category"]) == (method, "r50", c)]) for c in CATEGORIES]
        np.testing.assert_allclose(bar_heights(ax, method), expected)
    assert [t.get_text() for t in ax.get_xticklabels()] == list(CATEGORIES)


def test_infinite_values_get_a_label_instead_of_a_bar(report):
    ax = plot_metric_by_category(report, "half", "cd").axes[0]
    assert len(bar_heights(ax, "SLT")) == 2 and len(bar_heights(ax, "input only")) == 3
    assert [t.get_text() for t in ax.texts] == ["inf"]
    ax = plot_metric_by_task(report, "cd").axes[0]  # the SLT's Half mean is inf too: a failure is not averaged away
    assert len(bar_heights(ax, "SLT")) == 1 and [t.get_text() for t in ax.texts] == ["inf"]


def test_several_metrics_side_by_side(report):
    fig = plot_evaluation(report, ("iou", "hd"))
    assert [ax.get_ylabel() for ax in fig.axes] == ["IOU (higher is better)", "HD (lower is better)"]


def test_bad_requests_are_one_line_errors(report):
    with pytest.raises(PoclabError, match="unknown metric 'f2'"):
        plot_metric_by_task(report, "f2")
    with pytest.raises(PoclabError, match="no rows for task 'oct'; it holds half, r50"):
        plot_metric_by_category(report, "oct")
    with pytest.raises(PoclabError, match="at least one metric"):
        plot_evaluation(report, ())
