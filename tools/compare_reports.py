"""Two ``poclab evaluate --json`` reports of the same split, compared shape by shape: is B better than A?

For every task both reports hold (or ``--tasks``) and every metric of ``--metrics``: both aggregates as the table
computes them, the difference B - A with a paired, stratified bootstrap interval, and how many shapes each scores
better (:mod:`poclab.evaluate.paired_comparison`). The model card quotes its output:

    poclab evaluate --checkpoint runs/a_half.pt --split val --no-baselines --json > a.json
    poclab evaluate --checkpoint runs/b_half.pt --split val --no-baselines --json > b.json
    python tools/compare_reports.py a.json b.json --metrics cd,f1
    python tools/compare_reports.py a.json a.json --method retrieval --method-b SLT   # two rows of one report
"""

from __future__ import annotations

import argparse
import json
import sys

from poclab.errors import PoclabError
from poclab.evaluate.evaluation import TASK_NAMES
from poclab.evaluate.paired_comparison import paired_difference


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="the first report (poclab evaluate --json output)")
    parser.add_argument("b", help="the second report, of the same split")
    parser.add_argument("--tasks", help="comma-separated tasks (default: every completion task in both reports)")
    parser.add_argument("--metrics", default="cd,f1", help="comma-separated metrics (default cd,f1)")
    parser.add_argument("--method", default="SLT", help="the table row to compare (default SLT)")
    parser.add_argument("--method-b", help="B's row, when it is another (e.g. --method retrieval --method-b SLT)")
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap draws")
    args = parser.parse_args(argv)
    try:
        reports = []
        for path in (args.a, args.b):
            try:
                with open(path) as f:
                    reports.append(json.load(f))
            except (OSError, json.JSONDecodeError) as error:
                raise PoclabError(f"cannot read the report {path}: {error}; pass a poclab evaluate --json output")
        if args.tasks:
            tasks = args.tasks.split(",")
        else:
            rows = (args.method, args.method_b or args.method)
            present = [{s["task"] for s in r.get("shapes", []) if s["method"] == m} for r, m in zip(reports, rows)]
            tasks = [t for t in TASK_NAMES if t in present[0] & present[1]]
        for task in tasks:
            for metric in args.metrics.split(","):
                print(paired_difference(reports[0], reports[1], task, metric, args.method, args.method_b,
                                        args.resamples, seed=args.seed).format_line())
    except PoclabError as error:
        print(f"compare_reports: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
