"""The paired comparison of two evaluation reports: aggregates as the table computes them, shape counts, the
bootstrap interval against its analytic width, infinite values and bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from poclab.errors import PoclabError
from poclab.evaluate.evaluation import aggregate
from poclab.evaluate.paired_comparison import paired_difference, shape_values

TOOL = Path(__file__).resolve().parents[1] / "tools" / "compare_reports.py"


def report(values: dict[str, list[float]], task: str = "oct", method: str = "SLT", metric: str = "cd") -> dict:
    """A report in the JSON form of ``poclab evaluate``: ``values[category]`` are the shapes' scores."""
    shapes = [
        {"shape_id": f"{i:06d}-{category}", "category": category, "method": method, "task": task,
         "metrics": {metric: value}}
        for category, scores in values.items() for i, value in enumerate(scores)
    ]  # fmt: skip
    return {"shapes": shapes}


def test_the_aggregate_is_the_tables_mean_of_category_means():
    values = {"chair": [0.1, 0.3, 0.8], "lamp": [2.0], "table": [0.2, 0.4]}  # unequal counts: not the pooled mean
    a = report(values)
    row = next(r for r in aggregate(a["shapes"], ["oct"]) if r.method == "SLT")
    result = paired_difference(a, a, "oct", "cd")
    assert result.a == pytest.approx(row.metrics["cd"]) == pytest.approx((0.4 + 2.0 + 0.3) / 3)
    assert result.difference == 0.0 and result.interval is None  # the lamp is alone in its category
    assert (result.b_better, result.a_better, result.ties, result.n_shapes) == (0, 0, 6, 6)
    assert result.sign_test_p == 1.0


def test_a_shift_of_every_shape_is_the_difference_and_its_interval():
    rng = np.random.default_rng(0)
    values = {c: list(rng.uniform(0.1, 1.0, 8)) for c in ("chair", "lamp", "vase")}
    lower = {c: [v - 0.05 for v in vs] for c, vs in values.items()}
    assert paired_difference(report(values), report(values), "oct", "cd").interval == (0.0, 0.0)
    result = paired_difference(report(values), report(lower), "oct", "cd")
    assert result.difference == pytest.approx(-0.05)
    assert result.interval == pytest.approx((-0.05, -0.05))
    assert (result.b_better, result.a_better) == (24, 0)  # lower CD is better
    assert result.sign_test_p == pytest.approx(2 * 0.5**24)  # all 24 one way: twice the chance of 24 heads
    higher = {c: [v + 0.05 for v in vs] for c, vs in values.items()}
    f1 = paired_difference(report(values, metric="f1"), report(higher, metric="f1"), "oct", "f1")
    assert (f1.b_better, f1.a_better) == (24, 0)  # higher F1 is better


def test_the_bootstrap_interval_has_the_width_of_the_mean_differences_standard_error():
    rng = np.random.default_rng(1)
    n = 400
    a = rng.uniform(0.0, 1.0, n)
    b = a + rng.normal(0.02, 0.1, n)
    result = paired_difference(report({"chair": list(a)}), report({"chair": list(b)}), "oct", "cd", resamples=4000)
    d = b - a
    expected = 2 * 1.96 * d.std() / math.sqrt(n)  # one category: the interval of a mean, by the central limit
    low, high = result.interval
    assert high - low == pytest.approx(expected, rel=0.15)
    assert low < result.difference < high
    assert result.difference == pytest.approx(d.mean())


def test_the_same_seed_gives_the_same_interval():
    rng = np.random.default_rng(2)
    a, b = report({"chair": list(rng.uniform(size=20))}), report({"chair": list(rng.uniform(size=20))})
    first, again = paired_difference(a, b, "oct", seed=3), paired_difference(a, b, "oct", seed=3)
    assert first.interval == again.interval
    assert paired_difference(a, b, "oct", seed=4).interval != first.interval


def test_an_infinite_value_leaves_out_the_interval_but_not_the_counts():
    a = report({"chair": [0.2, 0.3, 0.4]})
    b = json.loads(json.dumps(report({"chair": [0.1, math.inf, 0.5]})))  # the JSON's "inf" string, as saved
    assert shape_values(b, "oct", "SLT", "cd")["000001-chair"] == ("chair", math.inf)
    result = paired_difference(a, b, "oct", "cd")
    assert result.interval is None and result.b == math.inf and result.difference == math.inf
    assert (result.b_better, result.a_better, result.ties) == (1, 2, 0)
    assert "no interval (infinite values)" in result.format_line()


def test_a_category_of_one_shape_gives_no_interval():
    a = report({"chair": [0.2, 0.3], "lamp": [1.0]})
    b = report({"chair": [0.1, 0.4], "lamp": [0.5]})
    result = paired_difference(a, b, "oct", "cd")
    assert result.interval is None and result.no_interval == "a category with a single shape"
    assert result.difference == pytest.approx(((0.25 + 1.0) - (0.25 + 0.5)) / -2)


def test_two_rows_of_one_report():
    both = report({"chair": [0.5, 0.7]}, method="retrieval")
    both["shapes"] += report({"chair": [0.4, 0.9]})["shapes"]
    result = paired_difference(both, both, "oct", "cd", method="retrieval", method_b="SLT")
    assert result.difference == pytest.approx(0.05) and (result.b_better, result.a_better) == (1, 1)
    assert result.sign_test_p == pytest.approx(1.0)
    assert "retrieval vs SLT" in result.format_line()


def test_inaccurate_normals_compare_in_the_tables_unit_lower_is_better():
    percent = {"chair": [10.0, 30.0], "lamp": [50.0]}  # per shape, IN is stored in percent
    fewer = {"chair": [5.0, 30.0], "lamp": [40.0]}
    a, b = report(percent, metric="in"), report(fewer, metric="in")
    row = next(r for r in aggregate(a["shapes"], ["oct"]) if r.method == "SLT")
    result = paired_difference(a, b, "oct", "in")
    assert result.a == pytest.approx(row.metrics["in"]) == pytest.approx((0.2 + 0.5) / 2)  # a fraction
    assert result.difference == pytest.approx(((0.175 + 0.4) - (0.2 + 0.5)) / 2)
    assert (result.b_better, result.a_better, result.ties) == (2, 0, 1)  # fewer inaccurate normals is better


def test_bad_input_says_what_is_wrong():
    a = report({"chair": [0.1, 0.2]})
    with pytest.raises(PoclabError, match="cannot compare 'precision'"):
        paired_difference(a, a, "oct", "precision")
    with pytest.raises(PoclabError, match="different shapes"):
        paired_difference(a, report({"chair": [0.1]}), "oct")
    with pytest.raises(PoclabError, match="no scores of 'SLT' on task 'half'"):
        paired_difference(a, a, "half")
    with pytest.raises(PoclabError, match="no per-shape scores"):
        paired_difference({"rows": []}, a, "oct")


def test_the_command_prints_one_line_per_task_and_metric(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(report({"chair": [0.1, 0.2, 0.3]})))
    b.write_text(json.dumps(report({"chair": [0.1, 0.1, 0.1]})))
    done = subprocess.run([sys.executable, str(TOOL), str(a), str(b), "--metrics", "cd"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("oct") and "b better on 2 of 3 shapes" in lines[0]
    failed = subprocess.run([sys.executable, str(TOOL), str(a), str(tmp_path / "missing.json")],
                            capture_output=True, text=True)  # fmt: skip
    assert failed.returncode == 2 and failed.stderr.count("\n") == 1 and "cannot read the report" in failed.stderr
