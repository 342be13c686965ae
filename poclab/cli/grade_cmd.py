"""``poclab grade NOTEBOOK [--json]``: execute a filled-in exercise notebook and report each exercise.

The notebook runs top to bottom in a fresh kernel in its own directory (it is not written back); each check cell's
result is collected. Exit status 0 when every exercise passes, 1 when any fails, 2 for input that cannot be graded
(a missing file, not a notebook, a notebook with no exercise, a kernel that cannot start). The exercises are listed
in docs/exercises.md.

    poclab grade notebooks/exercises/ex01_tiles_and_masks.ipynb
    poclab grade notebooks/exercises/ex02_metrics.ipynb --json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from poclab.errors import PoclabError


def register(subparsers: argparse._SubParsersAction) -> None:
    from poclab.grading.runner import DEFAULT_TIMEOUT

    parser = subparsers.add_parser(
        "grade",
        help="execute an exercise notebook and report which exercises pass",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("notebook", type=Path, help="a filled-in notebook of notebooks/exercises/ (.ipynb)")
    parser.add_argument("--json", action="store_true",
                        help='print {"exercises": [{"name", "passed", "message"}, ...]} instead of a table')
    parser.add_argument("--timeout", type=int, default=DEFAULT_TIMEOUT,
                        help=f"most seconds one cell may run (default {DEFAULT_TIMEOUT})")
    parser.add_argument("--kernel", default="python3", help="Jupyter kernel to run it in (default python3)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from poclab.grading.runner import grade_notebook

    if args.timeout <= 0:
        raise PoclabError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    results = grade_notebook(args.notebook, timeout=args.timeout, kernel=args.kernel)
    if args.json:
        print(json.dumps({"exercises": [r.to_dict() for r in results]}, indent=2))
    else:
        passed = sum(r.passed for r in results)
        print(f"{args.notebook}: {passed} of {len(results)} exercises passed")
        width = max(len(r.name) for r in results)
        for r in results:
            print(f"  PASS  {r.name}" if r.passed else f"  FAIL  {r.name:<{width}}  {r.message}")
    return 0 if all(r.passed for r in results) else 1
